"""``--data SPEC`` parsing: which data set, where it lives, and its options.

| spec | data set |
| --- | --- |
| ``synthetic`` | procedural shapes, 12 classes (embedded default for classification) |
| ``synthetic-parts`` | procedural objects with part labels, 4 categories / 10 parts (default for segmentation) |
| ``folder:ROOT`` | your own ``ROOT/<class>/<split>/<file>`` tree (also ModelNet10/40 as files) |
| ``modelnet40:ROOT`` | ``modelnet40_ply_hdf5_2048`` or ``modelnet40_normal_resampled`` (detected from the files) |
| ``scanobjectnn:ROOT`` | ScanObjectNN h5 (``main_split`` / ``main_split_nobg``; option ``variant``) |
| ``shapenetpart:ROOT`` | ``shapenetcore_partanno_segmentation_benchmark_v0_normal`` |
| ``simulated`` | simulated LiDAR street scenes, KITTI-like (embedded default for detection) |
| ``kitti:ROOT`` | a KITTI object-detection tree (``training/``, optional ``ImageSets/``) |
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

SPECS = ("synthetic", "synthetic-parts", "folder:ROOT", "modelnet40:ROOT", "scanobjectnn:ROOT", "shapenetpart:ROOT",
         "simulated", "kitti:ROOT")


def _pick(options: dict[str, Any], *keys: str) -> dict[str, Any]:
    return {k: options[k] for k in keys if k in options}


def build_dataset(spec: str, split: str, num_points: int, seed: int = 0, **options) -> Dataset:
    """Dataset for ``spec`` and ``split`` (``train``, ``val`` or ``test``).

    ``options`` are the other keys of the config's ``data`` section; each data set takes those it
    knows (``train_size``/``val_size``/``test_size`` for the synthetic sets, ``variant`` and
    ``background`` for ScanObjectNN, ``use_normals`` for ModelNet40 normal_resampled,
    ``val_fraction`` for carved validation splits; ``frame_seed`` and ``cache`` for the simulated
    scenes, ``image_size`` for KITTI trees without ``image_2/``).
    """
    kind, _, root = spec.partition(":")
    kind = kind.lower()
    if kind in ("synthetic", "synthetic-parts"):
        size = options.get(f"{split}_size")
        if kind == "synthetic":
            from .synthetic import SyntheticShapes
            return SyntheticShapes(split=split, n_points=num_points, seed=seed, size=size)
        from .synthetic_parts import SyntheticParts
        return SyntheticParts(split=split, size=size, num_points=num_points, seed=seed)
    if kind in ("simulated", "kitti"):
        return _scenes(kind, root, split, num_points, seed, options)
    if kind not in ("folder", "modelnet40", "scanobjectnn", "shapenetpart"):
        raise ValueError(f"unknown data spec {spec!r}; supported: {', '.join(SPECS)}")
    if not root:
        raise ValueError(f"data spec '{kind}' needs a path: {kind}:/path/to/root")
    common = dict(split=split, num_points=num_points, seed=seed)
    if kind == "folder":
        from .folder import FolderDataset
        return FolderDataset(root, **common, **_pick(options, "val_fraction", "sampling", "columns"))
    if kind == "modelnet40":
        from .modelnet import ModelNet40H5, ModelNet40Normal
        if list(Path(root).glob("ply_data_*.h5")):
            return ModelNet40H5(root, **common, **_pick(options, "val_fraction"))
        return ModelNet40Normal(root, **common, **_pick(options, "val_fraction", "use_normals", "fps", "prefix"))
    if kind == "scanobjectnn":
        from .scanobjectnn import ScanObjectNN
        return ScanObjectNN(root, **common, **_pick(options, "val_fraction", "variant", "background", "cache"))
    from .shapenetpart import ShapeNetPart
    return ShapeNetPart(root, **common, **_pick(options, "normalize"))


def _scenes(kind: str, root: str, split: str, num_points: int, seed: int, options: dict[str, Any]):
    """Detection frames (:mod:`pointenet.data.scenes`)."""
    from .scenes import KittiScenes, SimulatedScenes
    if kind == "simulated":
        return SimulatedScenes(split, options.get(f"{split}_size"), num_points, seed,
                               **_pick(options, "frame_seed", "cache", "sampling"))
    if not root:
        raise ValueError("data spec 'kitti' needs a path: kitti:/path/to/root")
    return KittiScenes(root, split, num_points, seed, **_pick(options, "image_size", "sampling"))
