"""Scene-level detection data sets: LiDAR frames cropped to the camera view and sampled to a fixed
number of points, with their ground truth, for ``--data kitti:ROOT`` and ``--data simulated``.

Every item is a dict::

    frame_id     str
    points       float32 [num_points, 4]   x, y, z (LiDAR frame, metres), reflectance
    gt_boxes     float32 [M, 7]            LiDAR boxes (x, y, z centre, l, w, h, yaw), DontCare excluded
    gt_names     object  [M]               their KITTI types (Car, Van, Pedestrian, ...)
    annotation   dict | None               the frame's KITTI label (DontCare included), for AP
    calib        Calibration
    image_size   (height, width)

Point sampling (:func:`sample_points`, option ``sampling``): points within the camera's field of
view are kept; when there are more than ``num_points``:

- ``far`` (default; PointRCNN's rule with a cap): the points farther than ``far`` metres (planar
  range, 40 m) are kept -- at most ``far_fraction`` (1/2) of the budget, drawn at random when
  there are more -- and the near ones are drawn at random without replacement to fill the rest
  (distant objects have few points to spare). PointRCNN keeps every far point (its 16,384-point
  budget holds them all); the cap matters for small budgets: a 4,096-point frame would otherwise
  be up to 60 % far points, and at 2,048 points some frames would have no near point left at all.
  The price is a density cliff at ``far``: objects just inside it keep a smaller share of their
  points than objects just beyond it.
- ``random``: a uniform random subset without replacement; every point is kept with the same
  probability ``num_points / N``, at any range.
- ``stratified``: the same share of every 10 m band of planar range (largest remainders), each
  band's points drawn at random: density proportional to the full frame's in every band, exactly.
- ``range_weighted``: a weighted random subset without replacement, each point's weight its squared
  planar range (at least ``RANGE_WEIGHT_MIN`` metres): a LiDAR's density falls about as the
  square of the range, so far points are kept with a higher probability than near ones, smoothly
  (no cliff), and a distant object keeps more of its few points than under ``stratified``.

When there are fewer points than ``num_points``, all points are kept and random ones repeated.

Training frames are re-sampled at every access (a different subset each epoch); validation and
test frames always get the same subset (seeded by the frame index).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .kitti import Calibration, KittiDetection, fov_mask

__all__ = ["sample_points", "SimulatedScenes", "KittiScenes", "SPLIT_CODES", "FAR_RANGE", "SAMPLINGS"]

#: Points beyond this planar range (metres) are always kept by :func:`sample_points` (rule ``far``).
FAR_RANGE = 40.0
#: Point-sampling rules of :func:`sample_points`.
SAMPLINGS = ("far", "random", "stratified", "range_weighted")
#: Ranges below this (metres) weigh as this range under the ``range_weighted`` rule.
RANGE_WEIGHT_MIN = 5.0
#: Width (metres of planar range) of the bands of the ``stratified`` rule.
BAND_WIDTH = 10.0
#: Frame ``i`` of split ``s`` of the simulated set is ``simulate_frame((frame_seed, SPLIT_CODES[s], i))``.
SPLIT_CODES = {"train": 0, "val": 1, "test": 2}
_ANN_KEYS = ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score")


def sample_points(points: np.ndarray, num_points: int, rng: np.random.Generator,
                  far: float = FAR_RANGE, far_fraction: float = 0.5, rule: str = "far") -> np.ndarray:
    """Indices ``int64 [num_points]`` into ``points [N, 3+]`` (``N >= 1``), in random order.

    More points than ``num_points``, by ``rule``: ``far``, the points at planar range ``>= far``
    (all of them, or a random ``far_fraction`` of the budget when they are more) plus a random
    subset of the near ones filling the rest; ``random``, a uniform random subset; ``stratified``,
    the same share of every :data:`BAND_WIDTH` band of planar range; ``range_weighted``, a random
    subset weighted by squared planar range. Fewer: every point once, then random repeats.
    """
    if rule not in SAMPLINGS:
        raise ValueError(f"sampling={rule!r}; choose one of {', '.join(SAMPLINGS)}")
    n = len(points)
    if n == 0:
        raise ValueError("cannot sample points from an empty frame (no LiDAR point in the camera view)")
    if n <= num_points:
        extra = rng.choice(n, num_points - n, replace=True) if num_points > n else np.zeros(0, np.int64)
        choice = np.concatenate([np.arange(n), extra])
    elif rule == "random":
        choice = rng.choice(n, num_points, replace=False)
    elif rule == "stratified":
        choice = _stratified(np.hypot(points[:, 0], points[:, 1]), num_points, rng)
    elif rule == "range_weighted":
        choice = _range_weighted(np.hypot(points[:, 0], points[:, 1]), num_points, rng)
    else:
        choice = _far_first(np.hypot(points[:, 0], points[:, 1]), num_points, rng, far, far_fraction)
    return rng.permutation(choice).astype(np.int64)


def _far_first(range_xy: np.ndarray, num_points: int, rng: np.random.Generator, far: float,
               far_fraction: float) -> np.ndarray:
    """PointRCNN's rule (capped): ``num_points`` indices into ``range_xy [N]``, ``N > num_points``."""
    far_idx, near_idx = np.flatnonzero(range_xy >= far), np.flatnonzero(range_xy < far)
    n_far = min(len(far_idx), max(int(num_points * far_fraction), num_points - len(near_idx)))
    far_idx = rng.choice(far_idx, n_far, replace=False) if n_far < len(far_idx) else far_idx
    return np.concatenate([far_idx, rng.choice(near_idx, num_points - n_far, replace=False)])


def _stratified(range_xy: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """``num_points`` indices into ``range_xy [N]`` (``N > num_points``): each band of planar range
    keeps ``num_points / N`` of its points, rounded by largest remainders, drawn at random."""
    band = np.floor(range_xy / BAND_WIDTH).astype(np.int64)
    bands, inverse, counts = np.unique(band, return_inverse=True, return_counts=True)
    quota = counts * (num_points / len(range_xy))
    take = np.floor(quota).astype(np.int64)
    take[np.argsort(take - quota)[:num_points - take.sum()]] += 1      # largest remainders first
    return np.concatenate([rng.choice(np.flatnonzero(inverse == k), take[k], replace=False)
                           for k in range(len(bands))])


def _range_weighted(range_xy: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """``num_points`` indices into ``range_xy [N]`` (``N > num_points``) drawn without replacement
    with weights ``max(range, RANGE_WEIGHT_MIN) ** 2`` (Efraimidis-Spirakis: the largest keys
    ``log(u) / w``, ``u`` uniform)."""
    w = np.maximum(range_xy, RANGE_WEIGHT_MIN) ** 2
    with np.errstate(divide="ignore"):
        keys = np.log(rng.random(len(w))) / w
    return np.argpartition(-keys, num_points - 1)[:num_points]


class _Scenes:
    """Shared logic: FOV crop once (memoised), sample at access. ``classes``: the detected types."""

    classes = ("Car", "Pedestrian", "Cyclist")

    def __init__(self, split: str, num_points: int, seed: int, sampling: str = "far"):
        if num_points < 1:
            raise ValueError(f"num_points must be positive, got {num_points}")
        if sampling not in SAMPLINGS:
            raise ValueError(f"data.sampling={sampling!r}; choose one of {', '.join(SAMPLINGS)}")
        self.split, self.num_points, self.seed, self.sampling = split, int(num_points), int(seed), sampling
        self.train = split == "train"
        self._rng = np.random.default_rng([self.seed, 7])
        self._frames: dict[int, dict] = {}

    def _load(self, index: int) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def frame(self, index: int) -> dict:
        """The whole FOV-cropped frame (all its points), memoised."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        index %= len(self)
        if index not in self._frames:
            self._frames[index] = self._load(index)
        return self._frames[index]

    def __getitem__(self, index: int) -> dict:
        f = self.frame(index)
        rng = self._rng if self.train else np.random.default_rng([self.seed, 11, index])
        idx = sample_points(f["points"], self.num_points, rng, rule=self.sampling)
        return dict(f, points=f["points"][idx])


def _crop(points: np.ndarray, calib: Calibration, image_size) -> np.ndarray:
    return np.ascontiguousarray(points[fov_mask(points, calib, image_size)], dtype=np.float32)


class SimulatedScenes(_Scenes):
    """Frames of :mod:`pointenet.data.lidar_sim` generated in memory (deterministic by seed).

    Frame ``i`` is ``simulate_frame((frame_seed, SPLIT_CODES[split], i))``: train, val and test
    frames come from disjoint seeds. ``cache``: optional folder where generated frames are stored
    (``sim-v{SIMULATOR_VERSION}-{frame_seed}-{split code}-{i}.npz``, about 0.3 MB each) and read
    back by later runs (the simulator takes about half a second per frame; frames of an older
    simulator version are not reused); ``"auto"`` is ``$XDG_CACHE_HOME/pointenet/simulated`` (default
    ``~/.cache/pointenet/simulated``). ``sampling``: the rule of :func:`sample_points`.
    """

    def __init__(self, split: str = "train", size: int | None = None, num_points: int = 16384,
                 seed: int = 0, frame_seed: int = 0, cache: str | None = None, sampling: str = "far"):
        if split not in SPLIT_CODES:
            raise ValueError(f"unknown split {split!r} for the simulated data set; choose train, val or test")
        super().__init__(split, num_points, seed, sampling)
        default = {"train": 200, "val": 50, "test": 50}[split]
        self.size = int(default if size is None else size)
        if self.size < 1:
            raise ValueError(f"{split}_size must be at least 1, got {self.size}")
        self.frame_seed = int(frame_seed)
        if cache == "auto":
            cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "pointenet" / "simulated"
        self.cache = Path(cache).expanduser() if cache else None

    def __len__(self) -> int:
        return self.size

    def _seed(self, index: int) -> tuple[int, int, int]:
        return (self.frame_seed, SPLIT_CODES[self.split], int(index))

    def _load(self, index: int) -> dict:
        from .lidar_sim import SIMULATOR_VERSION, default_calibration, simulate_frame

        path = None
        if self.cache is not None:
            path = self.cache / ("sim-v%d-%d-%d-%d.npz" % (SIMULATOR_VERSION, *self._seed(index)))
            if path.is_file():
                return self._from_npz(path, index, default_calibration())
        f = simulate_frame(self._seed(index))
        out = {"frame_id": f"{self.split}-{index:06d}", "points": _crop(f["points"], f["calib"], f["image_size"]),
               "gt_boxes": f["gt_boxes"].astype(np.float32).reshape(-1, 7), "gt_names": f["gt_names"],
               "annotation": f["annotation"], "calib": f["calib"], "image_size": tuple(f["image_size"])}
        if path is not None:
            self._to_npz(path, out)
        return out

    @staticmethod
    def _to_npz(path: Path, f: dict) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        ann = {f"ann_{k}": (v.astype(str) if v.dtype == object else v) for k, v in f["annotation"].items()}
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, points=f["points"], gt_boxes=f["gt_boxes"], gt_names=f["gt_names"].astype(str), **ann)
        os.replace(tmp, path)

    def _from_npz(self, path: Path, index: int, calib: Calibration) -> dict:
        from .lidar_sim import IMAGE_SIZE

        with np.load(path, allow_pickle=False) as z:
            ann = {k: z[f"ann_{k}"] for k in _ANN_KEYS}
            ann["name"] = ann["name"].astype(object)
            return {"frame_id": f"{self.split}-{index:06d}", "points": z["points"], "gt_boxes": z["gt_boxes"],
                    "gt_names": z["gt_names"].astype(object), "annotation": ann, "calib": calib,
                    "image_size": tuple(IMAGE_SIZE)}


class KittiScenes(_Scenes):
    """KITTI-format frames (:class:`~pointenet.data.kitti.KittiDetection`) for training and evaluation.

    ``split``: ``train`` / ``val`` read ``ROOT/ImageSets/{train,val}.txt`` from ``training/`` when
    the file exists, otherwise every frame of ``training/`` (a folder without image sets: then
    train and val are the same frames, say so when you report numbers); ``test`` reads
    ``ImageSets/test.txt`` of ``training/`` (a labelled test split you carved out) and is refused
    otherwise; ``training`` / ``testing`` take a whole folder (``testing`` has no labels: predict only).
    ``sampling``: the rule of :func:`sample_points`.
    """

    def __init__(self, root: str, split: str = "train", num_points: int = 16384, seed: int = 0,
                 image_size=None, sampling: str = "far"):
        super().__init__(split, num_points, seed, sampling)
        root = Path(root)
        folder, imageset = self._resolve(root, split)
        self.kitti = KittiDetection(root, folder, imageset=imageset, image_size=image_size)
        self.has_labels = self.kitti.has_labels

    @staticmethod
    def _resolve(root: Path, split: str) -> tuple[str, str | None]:
        if split in ("training", "testing"):
            return split, None
        sets = root / "ImageSets"
        if split in ("train", "val", "trainval"):
            return "training", split if (sets / f"{split}.txt").is_file() else None
        if split == "test":
            if (sets / "test.txt").is_file() and (root / "training" / "label_2").is_dir():
                return "training", "test"
            raise ValueError(f"{root}: no labelled test split (ImageSets/test.txt of training/)")
        raise ValueError(f"unknown KITTI split {split!r}; choose train, val, test, trainval, training or testing")

    def __len__(self) -> int:
        return len(self.kitti)

    def _load(self, index: int) -> dict:
        item = self.kitti[index]
        out = {"frame_id": item["frame_id"], "points": _crop(item["points"], item["calib"], item["image_size"]),
               "calib": item["calib"], "image_size": tuple(item["image_size"]),
               "gt_boxes": np.asarray(item.get("gt_boxes", np.zeros((0, 7))), np.float32).reshape(-1, 7),
               "gt_names": np.asarray(item.get("gt_names", np.zeros(0, object)), dtype=object),
               "annotation": item.get("annotation")}
        if not len(out["points"]):
            raise ValueError(f"{self.kitti.velodyne_dir / (item['frame_id'] + '.bin')}: no LiDAR point "
                             f"falls in the camera's field of view (check the calibration file)")
        return out
