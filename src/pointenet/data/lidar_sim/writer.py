"""Simulated frames written as a KITTI object-detection tree."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..kitti_label import write_label
from .frame import simulate_frame
from .png import blank_png
from .sensor import IMAGE_SIZE, Sensor

_FOLDERS = ("velodyne", "label_2", "calib", "image_2")


def write_simulated_kitti(root: str | os.PathLike, n_frames: int, seed: int = 0, val_fraction: float = 0.2,
                          overwrite: bool = False, sensor: Sensor | None = None) -> dict:
    """Simulate ``n_frames`` frames into a KITTI object-detection tree under ``root``.

    Writes ``ROOT/training/{velodyne/*.bin, label_2/*.txt, calib/*.txt, image_2/*.png}`` (the
    images are black, of the calibration's size) and ``ROOT/ImageSets/{train,val,trainval}.txt``
    (``round(n_frames * val_fraction)`` frames, chosen at random by ``seed``, go to ``val``).
    Frame ``i`` (id ``f"{i:06d}"``) is ``simulate_frame((seed, i))``.  Refuses to write into a
    ``ROOT/training`` that already holds files unless ``overwrite``.

    Returns a summary dict: ``root``, ``frames``, ``train``, ``val``, ``objects`` (count per
    class), ``points_per_frame`` (mean), ``seconds``, ``frames_per_minute``.
    """
    root = Path(root)
    dirs = _prepare(root, n_frames, val_fraction, overwrite)
    png = blank_png(*IMAGE_SIZE)
    start = time.perf_counter()
    objects: dict[str, int] = {}
    n_points = 0
    ids = [f"{i:06d}" for i in range(int(n_frames))]
    for i, fid in enumerate(ids):
        frame = simulate_frame((int(seed), i), sensor)
        _write_frame(dirs, fid, frame, png)
        for name in frame["annotation"]["name"]:
            objects[name] = objects.get(name, 0) + 1
        n_points += len(frame["points"])
    seconds = time.perf_counter() - start
    splits = _write_splits(root, ids, seed, val_fraction)
    return {"root": str(root), "frames": len(ids), "train": len(splits["train"]), "val": len(splits["val"]),
            "objects": dict(sorted(objects.items())), "points_per_frame": n_points / len(ids),
            "seconds": round(seconds, 3), "frames_per_minute": round(60 * len(ids) / max(seconds, 1e-9), 1)}


def _prepare(root: Path, n_frames: int, val_fraction: float, overwrite: bool) -> dict[str, Path]:
    """Check the arguments, make the tree's folders; returns ``{folder name: path}`` under ``training``."""
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    training = root / "training"
    if training.is_dir() and any(training.iterdir()) and not overwrite:
        raise ValueError(f"{training}: already holds files; choose an empty folder or overwrite (--overwrite)")
    dirs = {k: training / k for k in _FOLDERS}
    for d in [*dirs.values(), root / "ImageSets"]:
        d.mkdir(parents=True, exist_ok=True)
    return dirs


def _write_frame(dirs: dict[str, Path], fid: str, frame: dict, png: bytes) -> None:
    """The four files of one frame: velodyne scan, label, calibration, image."""
    frame["points"].astype("<f4").tofile(dirs["velodyne"] / f"{fid}.bin")
    write_label(dirs["label_2"] / f"{fid}.txt", frame["annotation"], with_score=False)
    frame["calib"].save(dirs["calib"] / f"{fid}.txt")
    (dirs["image_2"] / f"{fid}.png").write_bytes(png)


def _write_splits(root: Path, ids: list[str], seed: int, val_fraction: float) -> dict[str, list[str]]:
    """``ImageSets/{train,val,trainval}.txt``: a random ``val_fraction`` of the frames (by ``seed``) to val."""
    n_val = int(round(len(ids) * val_fraction))
    val = set(np.random.default_rng([int(seed), 2 ** 31]).permutation(len(ids))[:n_val].tolist())
    splits = {"train": [f for i, f in enumerate(ids) if i not in val],
              "val": [f for i, f in enumerate(ids) if i in val], "trainval": ids}
    for name, frame_ids in splits.items():
        (root / "ImageSets" / f"{name}.txt").write_text("".join(f + "\n" for f in frame_ids), encoding="ascii")
    return splits
