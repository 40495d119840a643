"""Users' own data (and ModelNet10/40 as files): a ``<class>/<split>/<file>`` folder tree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from .io import SUPPORTED_SUFFIXES, parse_columns, read_points
from .transforms import normalize_unit_sphere, resample

LAYOUT = ("expected a folder tree ROOT/<class>/<split>/<file>, e.g. ROOT/chair/train/chair_0001.pcd, "
          f"with files ending in {', '.join(SUPPORTED_SUFFIXES)}")


def _files(root: Path, split: str) -> tuple[list[str], list[tuple[Path, int]]]:
    if not root.is_dir():
        raise ValueError(f"data folder {root} does not exist; {LAYOUT}")
    classes = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    items = []
    for label, name in enumerate(classes):
        folder = root / name / split
        if folder.is_dir():
            items += [(f, label) for f in sorted(folder.iterdir()) if f.suffix.lower() in SUPPORTED_SUFFIXES]
    return classes, items


class FolderDataset(Dataset):
    """Point clouds from a ``<class>/<split>/<file>`` tree, normalised to the unit sphere.

    Splits present as folders are used as they are. A ``val`` split that is not on disk is carved
    out of ``train`` (``val_fraction`` of each class, chosen by ``seed``) and those files are left
    out of ``train``, so tuning never sees the test split. ``val_fraction=0`` trains on every
    ``train`` file and leaves ``val`` empty (a final model trained for a fixed epoch count).

    ``sampling`` chooses the ``num_points`` rows of a file with more: ``first`` (the first rows, every
    time) or ``random`` (a new random subset each time a ``train`` item is read, drawn from torch's
    seeded global generator; other splits keep the first rows so that evaluation is repeatable).

    ``columns`` says what the columns of headerless files (``.npy``, text without a name row) hold:
    ``xyz`` (the default: further columns are not read), ``xyz+normals``, ``xyz+rgb`` or a list of
    names such as ``[x, y, z, nx, ny, nz]`` (:func:`~pointenet.data.io.parse_columns`). PCD, PLY
    and OFF files name their columns themselves.

    Items: ``dict(points=float32 [num_points, C], label=int64 scalar)`` with ``C`` 3 or 6 (normals).
    """

    SAMPLING = ("first", "random")

    def __init__(self, root: str | Path, split: str = "train", num_points: int = 1024,
                 val_fraction: float = 0.1, seed: int = 0, sampling: str = "first",
                 columns: str | list[str] | None = None):
        if sampling not in self.SAMPLING:
            raise ValueError(f"data.sampling={sampling!r}; choose one of {', '.join(self.SAMPLING)}")
        self.columns = parse_columns(columns, "data.columns")
        self.root, self.split, self.num_points = Path(root), split, num_points
        self.random_subsets = sampling == "random" and split == "train"
        classes, items = _files(self.root, split)
        if not items and split == "val":
            classes, items = _files(self.root, "train")
            items = self._carve(items, val_fraction, seed, take_val=True)
        elif split == "train" and not _files(self.root, "val")[1]:
            items = self._carve(items, val_fraction, seed, take_val=False)
        if not classes:
            raise ValueError(f"no class folders in {self.root}; {LAYOUT}")
        if not items and not (split == "val" and val_fraction == 0):  # 0: train on every shape
            raise ValueError(f"no '{split}' files under {self.root}; {LAYOUT}")
        self.classes, self.items = classes, items
        self.num_classes = len(classes)

    @staticmethod
    def _carve(items, fraction, seed, take_val):
        rng = np.random.default_rng(seed)
        labels = np.array([lab for _, lab in items])
        val = np.zeros(len(items), dtype=bool)
        for lab in np.unique(labels):
            idx = np.flatnonzero(labels == lab)
            n_val = int(round(len(idx) * fraction))
            val[rng.permutation(idx)[:n_val]] = True
        return [it for it, v in zip(items, val) if v == take_val]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        path, label = self.items[i]
        rng = np.random.default_rng(int(torch.randint(2**62, ()))) if self.random_subsets else None
        pts = normalize_unit_sphere(resample(read_points(path, self.num_points, columns=self.columns),
                                                   self.num_points, rng))
        return {"points": torch.from_numpy(pts), "label": torch.tensor(label, dtype=torch.long)}
