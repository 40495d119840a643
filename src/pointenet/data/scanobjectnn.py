"""ScanObjectNN (Uy et al., ICCV 2019) from its official HDF5 download (needs ``h5py``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..ops.fps import farthest_point_sample
from .modelnet import _item, check_args, check_labels, check_root, read_h5_arrays, split_indices

__all__ = ["ScanObjectNN", "SCANOBJECTNN_CLASSES", "VARIANTS"]

SCANOBJECTNN_CLASSES = ("bag", "bin", "box", "cabinet", "chair", "desk", "display", "door", "shelf",
                        "table", "bed", "pillow", "sink", "sofa", "toilet")

# variant -> (folder, or None for "main_split" / "main_split_nobg" by `background`; file suffix)
VARIANTS = {
    "OBJ_ONLY": ("main_split_nobg", ""),
    "OBJ_BG": ("main_split", ""),
    "PB_T50_RS": (None, "_augmentedrot_scale75"),
}

LAYOUT = ("expected ROOT/main_split/ (objects with background) and/or ROOT/main_split_nobg/ (without), "
          "holding training_objectdataset.h5 and test_objectdataset.h5 (OBJ_ONLY: main_split_nobg, "
          "OBJ_BG: main_split) and training_objectdataset_augmentedrot_scale75.h5 and "
          "test_objectdataset_augmentedrot_scale75.h5 (PB_T50_RS), each with datasets "
          "'data' [M, 2048, 3] float32 and 'label' [M] int")

FPS_BATCH = 256


def scanobjectnn_file(root: Path, split: str, variant: str, background: bool) -> Path:
    """The HDF5 file of ``variant`` that holds ``split`` (``val`` lives in the training file)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {tuple(VARIANTS)}, got {variant!r}")
    check_root(root, LAYOUT)
    folder, suffix = VARIANTS[variant]
    folder = folder or ("main_split" if background else "main_split_nobg")
    stem = "test" if split == "test" else "training"
    path = root / folder / f"{stem}_objectdataset{suffix}.h5"
    if not path.is_file():
        raise ValueError(f"{path}: no such file (variant {variant}); {LAYOUT}")
    return path


def fps_indices(points: np.ndarray, n: int, batch: int | None = None) -> np.ndarray:
    """Farthest point sampling (from point 0) of ``[M, P, 3]`` clouds, in batches: int64 ``[M, n]``."""
    batch = batch or FPS_BATCH
    out = [farthest_point_sample(torch.from_numpy(points[b: b + batch]), n, start_idx=0).numpy()
           for b in range(0, len(points), batch)]
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, n), dtype=np.int64)


def _load_cache(path: Path, source: Path, shape: tuple[int, int], n_source: int) -> np.ndarray | None:
    """Cached FPS indices, or ``None`` when absent, older than ``source``, unreadable or mismatched."""
    try:
        if not path.is_file() or path.stat().st_mtime < source.stat().st_mtime:
            return None
        idx = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    if idx.shape != shape or idx.dtype.kind not in "iu":
        return None
    if idx.size and not 0 <= idx.min() <= idx.max() < n_source:
        return None
    return idx.astype(np.int64)


def _save_cache(path: Path, idx: np.ndarray) -> bool:
    """Write ``idx`` to ``path`` atomically; ``False`` (nothing written) when the folder is read-only."""
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.save(f, idx)
        os.replace(tmp, path)
        return True
    except OSError:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        return False


class ScanObjectNN(Dataset):
    """ScanObjectNN object classification: 15 classes, 2048 points per object (needs ``h5py``).

    Layout (the official ``h5_files`` download)::

        ROOT/main_split/training_objectdataset.h5                        OBJ_BG train
        ROOT/main_split/test_objectdataset.h5                            OBJ_BG test
        ROOT/main_split/training_objectdataset_augmentedrot_scale75.h5   PB_T50_RS train
        ROOT/main_split/test_objectdataset_augmentedrot_scale75.h5       PB_T50_RS test
        ROOT/main_split_nobg/...                                         same names, no background
                                                                         (OBJ_ONLY uses this folder)

    Each file holds ``data`` [M, 2048, 3] float32 and ``label`` [M] int in ``[0, 15)`` (names in
    :data:`SCANOBJECTNN_CLASSES`). ``background`` chooses the folder for PB_T50_RS only; OBJ_ONLY
    and OBJ_BG fix it. There is no validation split: ``val`` is carved out of the training file.

    Points are used as stored (the files are already normalised); nothing is rescaled here.
    ``train`` items are a random subset of ``num_points`` of the 2048 points, drawn with
    ``np.random.default_rng((seed, index, self.epoch))`` (the trainer may set ``epoch``). ``test``
    and ``val`` items are the ``num_points`` farthest-point samples (from point 0), computed once;
    for ``test`` with ``cache=True`` they are saved as ``<h5 stem>_fps<num_points>.npy`` next to
    the h5 file and reused (kept in memory when the folder is read-only).

    Items: ``dict(points=float32 [num_points, 3], label=int64 scalar)``.
    """

    def __init__(self, root: str | Path, split: str = "train", num_points: int = 1024,
                 variant: str = "PB_T50_RS", background: bool = True, seed: int = 0,
                 val_fraction: float = 0.1, cache: bool = True):
        check_args(split, num_points, val_fraction)
        self.root, self.split, self.num_points = Path(root), split, num_points
        self.variant, self.seed, self.epoch, self.cache_file = variant, seed, 0, None
        self.classes, self.num_classes = list(SCANOBJECTNN_CLASSES), len(SCANOBJECTNN_CLASSES)
        self.path = scanobjectnn_file(self.root, split, variant, background)
        data, labels = read_h5_arrays(self.path)
        if data.shape[1] < num_points:
            raise ValueError(f"{self.path}: holds {data.shape[1]} points per object, fewer than "
                             f"num_points={num_points}")
        check_labels(self.path, labels, self.num_classes)
        keep = split_indices(labels, split, val_fraction, seed)
        if not len(keep):
            raise ValueError(f"no '{split}' objects in {self.path} (val_fraction={val_fraction})")
        self.data = data if split == "test" else data[keep]
        self.labels = labels[keep]
        self.picks = None if split == "train" else self._eval_picks(cache and split == "test")

    def _eval_picks(self, cache: bool) -> np.ndarray:
        """FPS indices ``[M, num_points]`` of every object, from the cache file when valid."""
        target = self.path.with_name(f"{self.path.stem}_fps{self.num_points}.npy")
        shape = (len(self.data), self.num_points)
        idx = _load_cache(target, self.path, shape, self.data.shape[1]) if cache else None
        if idx is None:
            idx = fps_indices(self.data, self.num_points)
            if cache and _save_cache(target, idx):
                self.cache_file = target
        else:
            self.cache_file = target
        return idx

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> dict:
        if self.picks is not None:
            idx = self.picks[i]
        else:
            rng = np.random.default_rng((self.seed, i, self.epoch))
            idx = rng.choice(self.data.shape[1], self.num_points, replace=False)
        return _item(self.data[i, idx], int(self.labels[i]))
