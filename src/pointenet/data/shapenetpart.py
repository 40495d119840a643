"""ShapeNetPart (``shapenetcore_partanno_segmentation_benchmark_v0_normal``) for part segmentation.

Layout of ``root`` (the folder of the official archive)::

    root/synsetoffset2category.txt        one "<Name>\\t<synset>" line per category, e.g. "Airplane\\t02691156"
    root/<synset>/<shape id>.txt          one point a row: "x y z nx ny nz part" (part = global part id, as a float)
    root/train_test_split/shuffled_{train,val,test}_file_list.json
                                          JSON list of "shape_data/<synset>/<shape id>" strings

Categories are ordered by name (the standard order, Airplane = 0 ... Table = 15) and every
category owns a contiguous range of global part ids taken from :data:`PART_RANGES` (50 parts in
all); the ids in each file are checked against its category's range when the file is read.

Items: ``dict(points=float32 [num_points, 6] (xyz + normals), seg=int64 [num_points] global part
ids, category=int64 scalar)``. Every problem with the layout or a file raises ``ValueError``
naming the file or folder (file contents: :class:`~pointenet.data.io.PointFileError`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from .io import PointFileError, _decode, _err, _read_bytes, _rows_to_array, _text_lines
from .transforms import normalize_unit_sphere, resample

__all__ = ["ShapeNetPart", "read_part_file", "PART_RANGES", "NUM_PARTS", "SPLITS", "LAYOUT"]

PART_RANGES: dict[str, tuple[int, int]] = {
    "Airplane": (0, 3), "Bag": (4, 5), "Cap": (6, 7), "Car": (8, 11), "Chair": (12, 15),
    "Earphone": (16, 18), "Guitar": (19, 21), "Knife": (22, 23), "Lamp": (24, 27),
    "Laptop": (28, 29), "Motorbike": (30, 35), "Mug": (36, 37), "Pistol": (38, 40),
    "Rocket": (41, 43), "Skateboard": (44, 46), "Table": (47, 49),
}  # fmt: skip
"""Standard global part ids of each category, ``(first, last)`` inclusive."""

NUM_PARTS = 50
"""Size of the global part id space (the logits of a model cover all of it)."""

SPLITS: dict[str, tuple[str, ...]] = {"train": ("train",), "val": ("val",), "test": ("test",),
                                      "trainval": ("train", "val")}
"""Split names and the official split files they read (``trainval`` = train + val)."""

LAYOUT = ("expected the shapenetcore_partanno_segmentation_benchmark_v0_normal layout: "
          "ROOT/synsetoffset2category.txt ('<Name>\\t<synset>' lines), ROOT/<synset>/<id>.txt "
          "(rows 'x y z nx ny nz part'), ROOT/train_test_split/shuffled_{train,val,test}_file_list.json "
          "(JSON lists of 'shape_data/<synset>/<id>')")

COLUMNS = 7


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read as UTF-8 text ({e})") from None


def _read_categories(root: Path) -> list[tuple[str, str]]:
    """``(name, synset)`` pairs from ``synsetoffset2category.txt``, sorted by name."""
    path = root / "synsetoffset2category.txt"
    if not path.is_file():
        raise ValueError(f"{path}: missing; {LAYOUT}")
    pairs = []
    for no, line in _text_lines(_read_text(path)):
        toks = line.split()
        if len(toks) != 2:
            raise ValueError(f"{path}: line {no}: expected '<Name>\\t<synset>', got {line[:60]!r}; {LAYOUT}")
        if toks[0] not in PART_RANGES:
            raise ValueError(f"{path}: line {no}: unknown category {toks[0]!r}; "
                             f"expected names from {sorted(PART_RANGES)}")
        pairs.append((toks[0], toks[1]))
    if not pairs:
        raise ValueError(f"{path}: lists no categories; {LAYOUT}")
    names = [n for n, _ in pairs]
    if len(set(names)) != len(names) or len({s for _, s in pairs}) != len(pairs):
        raise ValueError(f"{path}: a category name or synset appears twice")
    return sorted(pairs)


def _read_split(root: Path, split: str) -> list[tuple[str, str]]:
    """``(synset, shape id)`` pairs listed in one official split file."""
    path = root / "train_test_split" / f"shuffled_{split}_file_list.json"
    if not path.is_file():
        raise ValueError(f"{path}: split file missing; {LAYOUT}")
    try:
        entries = json.loads(_read_text(path))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: malformed JSON ({e}); {LAYOUT}") from None
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected a JSON list of 'shape_data/<synset>/<id>' strings; {LAYOUT}")
    out = []
    for entry in entries:
        parts = entry.split("/") if isinstance(entry, str) else []
        if len(parts) < 2 or not all(parts[-2:]):
            raise ValueError(f"{path}: malformed entry {entry!r}; expected 'shape_data/<synset>/<id>'")
        out.append((parts[-2], parts[-1]))
    return out


def read_part_file(path: Path, parts: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Read one ``x y z nx ny nz part`` file and check its part ids against ``parts = (first, last)``.

    Returns ``(points float32 [N, 6], seg int64 [N])``; raises :class:`PointFileError` naming the file.
    """
    lines = _text_lines(_decode(path, _read_bytes(path)))
    if not lines:
        raise _err(path, "contains no points")
    try:
        table = _rows_to_array(path, lines, COLUMNS)
    except PointFileError as e:
        raise PointFileError(f"{e}; expected rows 'x y z nx ny nz part'") from None
    if not np.isfinite(table).all():
        raise _err(path, "holds NaN or infinite values")
    seg = table[:, 6]
    lo, hi = parts
    if (seg != np.round(seg)).any() or seg.min() < lo or seg.max() > hi:
        bad = seg[(seg != np.round(seg)) | (seg < lo) | (seg > hi)][0]
        raise _err(path, f"part id {bad:g} is not an integer in its category's range {lo}-{hi}")
    return table[:, :6].astype(np.float32), seg.astype(np.int64)


class ShapeNetPart(Dataset):
    """ShapeNetPart part-segmentation shapes (see the module docstring for the layout).

    Args:
        root: the ``shapenetcore_partanno_segmentation_benchmark_v0_normal`` folder.
        split: ``"train"``, ``"val"``, ``"test"`` or ``"trainval"`` (train + val, the usual
            training set of the published protocols).
        num_points: points per item. ``train``/``trainval`` pick a random subset (with
            replacement only when a shape has fewer points) from ``np.random.default_rng([seed,
            index])``, so an index always gives the same points; ``val``/``test`` keep the first
            ``num_points`` rows, repeated cyclically when there are fewer.
        seed: non-negative base seed of the training resampling.
        normalize: centre xyz at the shape's centroid and scale into the unit sphere (computed on
            all the file's points, before resampling); normals are left as they are.

    Attributes: ``categories`` (names, sorted), ``num_categories``, ``num_parts`` (50: the global
    id space), ``parts_of_category`` (per category, its list of global part ids), ``items``
    (``(path, category)`` per shape, in split-file order).
    """

    def __init__(self, root: str | Path, split: str = "train", num_points: int = 2048, seed: int = 0,
                 normalize: bool = True):
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLITS)}")
        if num_points < 1 or seed < 0:
            raise ValueError(f"num_points must be >= 1 and seed >= 0, got {num_points} and {seed}")
        self.root, self.split = Path(root), split
        self.num_points, self.seed, self.normalize = int(num_points), int(seed), normalize
        if not self.root.is_dir():
            raise ValueError(f"{self.root}: data folder does not exist; {LAYOUT}")
        pairs = _read_categories(self.root)
        self.categories: list[str] = [n for n, _ in pairs]
        self.num_categories = len(self.categories)
        self.num_parts = NUM_PARTS
        self.parts_of_category = [list(range(PART_RANGES[n][0], PART_RANGES[n][1] + 1))
                                  for n in self.categories]
        self.items = self._items({s: c for c, (_, s) in enumerate(pairs)})

    def _items(self, category_of: dict[str, int]) -> list[tuple[Path, int]]:
        items = []
        for name in SPLITS[self.split]:
            for synset, shape in _read_split(self.root, name):
                if synset not in category_of:
                    raise ValueError(f"{self.root / 'train_test_split'}/shuffled_{name}_file_list.json: "
                                     f"synset {synset!r} is not in synsetoffset2category.txt")
                folder = self.root / synset
                if not folder.is_dir():
                    raise ValueError(f"{folder}: category folder missing; {LAYOUT}")
                path = folder / f"{shape}.txt"
                if not path.is_file():
                    raise ValueError(f"{path}: shape file is missing (listed in "
                                     f"shuffled_{name}_file_list.json)")
                items.append((path, category_of[synset]))
        return items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        index = range(len(self.items))[i]  # normalises negative indices, raises IndexError
        path, cat = self.items[index]
        pts, seg = read_part_file(path, PART_RANGES[self.categories[cat]])
        if self.normalize:
            pts = normalize_unit_sphere(pts)
        rng = np.random.default_rng([self.seed, index]) if self.split in ("train", "trainval") else None
        rows = resample(np.arange(len(seg)), self.num_points, rng)
        return {"points": torch.from_numpy(pts[rows]), "seg": torch.from_numpy(seg[rows]),
                "category": torch.tensor(cat, dtype=torch.long)}

    def __repr__(self) -> str:
        return (f"ShapeNetPart(root={str(self.root)!r}, split={self.split!r}, size={len(self)}, "
                f"num_points={self.num_points})")
