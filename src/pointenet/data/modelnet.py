"""ModelNet40 / ModelNet10 in their two common benchmark downloads.

* :class:`ModelNet40H5`: ``modelnet40_ply_hdf5_2048`` (PointNet's HDF5 files, 2048 points per shape).
* :class:`ModelNet40Normal`: ``modelnet40_normal_resampled`` (PointNet++'s text files, 10000 points
  with normals per shape); its ModelNet10 lists are read as well.

Neither download has a validation split: ``split="val"`` is carved out of the training shapes
(``val_fraction`` of each class, chosen by ``np.random.default_rng(seed)``) and those shapes are
left out of ``split="train"``, as in :class:`~pointenet.data.folder.FolderDataset`.

The HDF5 helpers here (:func:`read_h5_arrays`) are shared with :mod:`pointenet.data.scanobjectnn`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..ops.fps import farthest_point_sample
from .folder import FolderDataset
from .io import PointFileError, read_txt
from .transforms import normalize_unit_sphere

__all__ = ["ModelNet40H5", "ModelNet40Normal", "read_h5_arrays", "SPLITS"]

SPLITS = ("train", "val", "test")

H5_LAYOUT = ("expected the modelnet40_ply_hdf5_2048 layout: ROOT/shape_names.txt (one class name "
             "per line) and ROOT/ply_data_train*.h5, ROOT/ply_data_test*.h5 (e.g. ply_data_train0.h5, "
             "ply_data_test0.h5), each with datasets 'data' [M, 2048, 3] float32 and 'label' [M, 1] int")

NORMAL_LAYOUT = ("expected the modelnet40_normal_resampled layout: ROOT/modelnet40_shape_names.txt, "
                 "ROOT/modelnet40_train.txt, ROOT/modelnet40_test.txt (or the modelnet10_* files), "
                 "listing shape ids such as airplane_0001 stored as ROOT/airplane/airplane_0001.txt "
                 "with comma-separated rows x,y,z,nx,ny,nz")


# ----------------------------------------------------------------------------- shared helpers


def _h5py():
    try:
        import h5py
    except ImportError:
        raise ImportError("reading .h5 files needs h5py: pip install 'pointenet[h5]'") from None
    return h5py


def check_args(split: str, num_points: int, val_fraction: float) -> None:
    """``ValueError`` for an unknown split, a non-positive point count or a fraction outside [0, 1)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if isinstance(num_points, bool) or not isinstance(num_points, (int, np.integer)) or num_points < 1:
        raise ValueError(f"num_points must be a positive integer, got {num_points!r}")
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")


def check_root(root: Path, layout: str) -> None:
    if not root.is_dir():
        raise ValueError(f"data folder {root} does not exist; {layout}")


def read_names(path: Path, layout: str) -> list[str]:
    """Class names, one per non-blank line of ``path``."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file; {layout}")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise ValueError(f"{path}: lists no class names; {layout}")
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: lists a class name twice")
    return names


def _h5_dataset(h5py, f, path: Path, key: str) -> np.ndarray:
    if key not in f or not isinstance(f[key], h5py.Dataset):
        raise PointFileError(f"{path}: no {key!r} dataset (has: {', '.join(f.keys()) or 'none'})")
    return np.asarray(f[key][()])


def read_h5_arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Datasets ``data`` and ``label`` of an HDF5 file as float32 ``[M, P, 3]`` and int64 ``[M]``.

    ``label`` may be ``[M]`` or ``[M, 1]`` of any integer dtype; ``data`` columns past the third
    are dropped. Raises :class:`PointFileError` (message starting with the path) for a missing or
    unreadable file, missing datasets, wrong shapes or dtypes, and non-finite coordinates.
    """
    h5py = _h5py()
    if not path.is_file():
        raise PointFileError(f"{path}: no such file")
    try:
        with h5py.File(path, "r") as f:
            data, label = _h5_dataset(h5py, f, path, "data"), _h5_dataset(h5py, f, path, "label")
    except OSError as e:
        raise PointFileError(f"{path}: cannot read as HDF5 ({e})") from None
    if data.ndim != 3 or data.shape[2] < 3 or data.dtype.kind != "f":
        raise PointFileError(f"{path}: 'data' must be float [M, P, 3], got {data.dtype} {list(data.shape)}")
    if label.dtype.kind not in "iu" or not (label.ndim == 1 or label.ndim == 2 and label.shape[1] == 1):
        got = f"{label.dtype} {list(label.shape)}"
        raise PointFileError(f"{path}: 'label' must be integer [M] or [M, 1], got {got}")
    if len(label) != len(data):
        raise PointFileError(f"{path}: 'data' holds {len(data)} shapes but 'label' {len(label)}")
    data = np.ascontiguousarray(data[..., :3], dtype=np.float32)
    if not np.isfinite(data).all():
        raise PointFileError(f"{path}: 'data' holds NaN or infinite coordinates")
    return data, label.reshape(-1).astype(np.int64)


def check_labels(path: Path, labels: np.ndarray, num_classes: int) -> None:
    bad = labels[(labels < 0) | (labels >= num_classes)]
    if len(bad):
        raise ValueError(f"{path}: label {int(bad[0])} is out of range; "
                         f"labels must be in [0, {num_classes}) for {num_classes} classes")


def split_indices(labels: np.ndarray, split: str, val_fraction: float, seed: int) -> np.ndarray:
    """Indices into ``labels`` that belong to ``split`` (val carved per class out of train)."""
    if split == "test":
        return np.arange(len(labels))
    items = list(enumerate(labels.tolist()))
    kept = FolderDataset._carve(items, val_fraction, seed, take_val=split == "val")
    return np.array([i for i, _ in kept], dtype=np.int64)


def _item(points: np.ndarray, label: int) -> dict:
    return {"points": torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            "label": torch.tensor(label, dtype=torch.long)}


# --------------------------------------------------------------------------------------- HDF5


class ModelNet40H5(Dataset):
    """ModelNet40 from PointNet's ``modelnet40_ply_hdf5_2048`` download (needs ``h5py``).

    Layout::

        ROOT/shape_names.txt          40 class names, one per line, in label order
        ROOT/ply_data_train0.h5 ...   'data' [M, 2048, 3] float32, 'label' [M, 1] uint8/int
        ROOT/ply_data_test0.h5 ...    (train_files.txt / test_files.txt may exist; not needed)

    All ``ply_data_train*.h5`` (for train/val) or ``ply_data_test*.h5`` files in ROOT are read,
    in sorted order, into memory. Each item keeps the first ``num_points`` of the 2048 points
    (the standard protocol), normalised to the unit sphere.

    Items: ``dict(points=float32 [num_points, 3], label=int64 scalar)``.
    """

    def __init__(self, root: str | Path, split: str = "train", num_points: int = 1024,
                 seed: int = 0, val_fraction: float = 0.1):
        self.root, self.split, self.num_points = Path(root), split, num_points
        check_args(split, num_points, val_fraction)
        check_root(self.root, H5_LAYOUT)
        self.classes = read_names(self.root / "shape_names.txt", H5_LAYOUT)
        self.num_classes = len(self.classes)
        data, labels = self._load("test" if split == "test" else "train")
        keep = split_indices(labels, split, val_fraction, seed)
        if not len(keep):
            raise ValueError(f"no '{split}' shapes in {self.root} (val_fraction={val_fraction})")
        self.data, self.labels = data[keep], labels[keep]

    def _load(self, part: str) -> tuple[np.ndarray, np.ndarray]:
        files = sorted(self.root.glob(f"ply_data_{part}*.h5"))
        if not files:
            raise ValueError(f"no ply_data_{part}*.h5 files in {self.root}; {H5_LAYOUT}")
        arrays = [read_h5_arrays(f) for f in files]
        for f, (data, labels) in zip(files, arrays):
            if data.shape[1] < self.num_points:
                raise ValueError(f"{f}: holds {data.shape[1]} points per shape, fewer than "
                                 f"num_points={self.num_points}")
            check_labels(f, labels, self.num_classes)
        width = min(a[0].shape[1] for a in arrays)
        return (np.concatenate([d[:, :width] for d, _ in arrays]),
                np.concatenate([lab for _, lab in arrays]))

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> dict:
        return _item(normalize_unit_sphere(self.data[i, : self.num_points]), int(self.labels[i]))


# --------------------------------------------------------------------------- normal_resampled


def _detect_prefix(root: Path, prefix: str | None) -> str:
    if prefix is not None:
        if prefix not in ("modelnet40", "modelnet10"):
            raise ValueError(f"prefix must be 'modelnet40', 'modelnet10' or None, got {prefix!r}")
        return prefix
    for candidate in ("modelnet40", "modelnet10"):
        if (root / f"{candidate}_shape_names.txt").is_file():
            return candidate
    raise ValueError(f"{root}: found neither modelnet40_shape_names.txt nor "
                     f"modelnet10_shape_names.txt; {NORMAL_LAYOUT}")


def _shape_list(root: Path, list_path: Path, classes: list[str]) -> list[tuple[Path, int]]:
    """``(file, label)`` for every shape id in a ``modelnet*_{train,test}.txt`` list."""
    if not list_path.is_file():
        raise ValueError(f"{list_path}: no such file; {NORMAL_LAYOUT}")
    index = {name: i for i, name in enumerate(classes)}
    items = []
    for no, line in enumerate(list_path.read_text().splitlines(), 1):
        sid = line.strip()
        if not sid:
            continue
        name, sep, number = sid.rpartition("_")
        if not sep or not number.isdigit() or name not in index:
            raise ValueError(f"{list_path} line {no}: shape id {sid!r} is not <class>_<number> "
                             f"with a class of {list_path.name.split('_')[0]}_shape_names.txt")
        path = root / name / f"{sid}.txt"
        if not path.is_file():
            raise PointFileError(f"{path}: no such file (listed in {list_path} line {no})")
        items.append((path, index[name]))
    if not items:
        raise ValueError(f"{list_path}: lists no shapes")
    return items


class ModelNet40Normal(Dataset):
    """ModelNet40 (or ModelNet10) from PointNet++'s ``modelnet40_normal_resampled`` download.

    Layout::

        ROOT/modelnet40_shape_names.txt   class names, one per line, in label order
        ROOT/modelnet40_train.txt         shape ids, one per line, e.g. airplane_0001
        ROOT/modelnet40_test.txt
        ROOT/airplane/airplane_0001.txt   10000 rows "x,y,z,nx,ny,nz"

    The ``modelnet10_*`` lists of the same download are used when ``prefix="modelnet10"``, or when
    only they exist (``prefix=None`` prefers ``modelnet40``). The class of a shape is its id
    without the trailing ``_NNNN``. Each item keeps the first ``num_points`` rows (or, with
    ``fps=True``, ``num_points`` rows chosen by farthest point sampling from row 0), with xyz
    normalised to the unit sphere and the normals kept as they are. Files are read on access.

    Items: ``dict(points=float32 [num_points, 6 if use_normals else 3], label=int64 scalar)``.
    """

    def __init__(self, root: str | Path, split: str = "train", num_points: int = 1024,
                 use_normals: bool = False, seed: int = 0, val_fraction: float = 0.1, *,
                 fps: bool = False, prefix: str | None = None):
        self.root, self.split, self.num_points = Path(root), split, num_points
        self.use_normals, self.fps = use_normals, fps
        check_args(split, num_points, val_fraction)
        check_root(self.root, NORMAL_LAYOUT)
        self.prefix = _detect_prefix(self.root, prefix)
        self.classes = read_names(self.root / f"{self.prefix}_shape_names.txt", NORMAL_LAYOUT)
        self.num_classes = len(self.classes)
        list_path = self.root / f"{self.prefix}_{'test' if split == 'test' else 'train'}.txt"
        items = _shape_list(self.root, list_path, self.classes)
        if split != "test":
            items = FolderDataset._carve(items, val_fraction, seed, take_val=split == "val")
        if not items:
            raise ValueError(f"no '{split}' shapes in {list_path} (val_fraction={val_fraction})")
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def _read(self, path: Path) -> np.ndarray:
        pts = read_txt(path, "xyz+normals" if self.use_normals else "xyz")
        if self.use_normals and pts.shape[1] < 6:
            raise PointFileError(f"{path}: has no normals (3 columns) but use_normals=True")
        if len(pts) < self.num_points:
            raise PointFileError(f"{path}: has {len(pts)} points, fewer than num_points={self.num_points}")
        return pts[:, : 6 if self.use_normals else 3]

    def __getitem__(self, i: int) -> dict:
        path, label = self.items[i]
        pts = self._read(path)
        if self.fps:
            idx = farthest_point_sample(torch.from_numpy(pts[None, :, :3]), self.num_points, 0)
            pts = pts[idx[0].numpy()]
        else:
            pts = pts[: self.num_points]
        return _item(normalize_unit_sphere(pts), label)
