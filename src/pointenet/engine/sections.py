"""The experiment config's sections, each key declared once with its default and meaning.

A config has three sections. ``model:`` holds the registered model's name and keyword arguments
(:func:`pointenet.models.registry.model_options`); ``data:`` and ``train:`` hold the fields of
:class:`DataSection` and :class:`TrainSection`. :func:`check_config` rejects any other key,
naming it and the closest valid keys.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from typing import Any

from ..models.registry import list_models, model_options

SECTIONS = ("model", "data", "train")


def option(default: Any, doc: str) -> Any:
    """A section's field: its default and one line on what it sets."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"doc": doc})
    return field(default=default, metadata={"doc": doc})


def _numbers(section: str, values: dict[str, Any], cls) -> dict[str, Any]:
    """``values`` with the fields declared ``int`` / ``float`` (or ``... | None``) converted,
    so that YAML strings such as ``3e-3`` become numbers; ``ValueError`` naming a bad one."""
    out = dict(values)
    for f in dataclasses.fields(cls):
        kind = str(f.type).split(" |")[0]
        if f.name not in out or out[f.name] is None or kind not in ("int", "float"):
            continue
        try:
            out[f.name] = int(out[f.name]) if kind == "int" else float(out[f.name])
        except (TypeError, ValueError):
            raise ValueError(f"{section}.{f.name}={out[f.name]!r} is not a number") from None
    return out


class _Section:
    """What the typed sections share: strict construction from a dict, and the dict of set keys."""

    NAME = ""

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None):
        """The section from a config's mapping; ``ValueError`` for an unknown key or a bad value."""
        values = dict(values or {})
        for key in values:
            if key not in cls.keys():
                raise ValueError(unknown_key(cls.NAME, key, cls.keys()))
        return cls(**_numbers(cls.NAME, values, cls))

    def options(self) -> dict[str, Any]:
        """The section as a mapping, keys left at None omitted (their user takes its own default)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclass
class DataSection(_Section):
    """``data:``: which data set, points per cloud, and loader options. Each data set takes the
    options it knows and ignores the others; an option left out (None) takes the loader's default."""

    NAME = "data"

    spec: str | None = option(None, "the data set, as --data SPEC: synthetic, folder:ROOT, modelnet40:ROOT, ...")
    num_points: int | None = option(None, "points per cloud fed to the model (default: model.num_points, else 1024)")
    train_size: int | None = option(None, "synthetic and simulated sets: clouds or frames in train")
    val_size: int | None = option(None, "synthetic and simulated sets: clouds or frames in val")
    test_size: int | None = option(None, "synthetic and simulated sets: clouds or frames in test")
    val_fraction: float | None = option(None, "share of each class carved out of train when no val split is on disk (0.1); 0: no validation, best.pt is the last epoch")
    sampling: str | None = option(None, "folder: which rows of a file with more points, first or "
                                    "random (first); simulated / kitti: far, random, stratified or range_weighted (far)")
    columns: str | list | None = option(None, "folder: what the columns of headerless files hold: xyz, "
                                              "xyz+normals, xyz+rgb or a list of names")
    variant: str | None = option(None, "ScanObjectNN: PB_T50_RS, OBJ_BG or OBJ_ONLY")
    background: bool | None = option(None, "ScanObjectNN: the main_split (with background) or main_split_nobg files")
    cache: Any = option(None, "ScanObjectNN: FPS cache; simulated: folder of generated frames (auto: ~/.cache)")
    use_normals: bool | None = option(None, "ModelNet40 normal_resampled: 6-channel input (xyz + normals)")
    fps: bool | None = option(None, "ModelNet40 normal_resampled: farthest point subsampling of each file")
    prefix: str | None = option(None, "ModelNet40 normal_resampled: modelnet40 or modelnet10 file lists")
    normalize: bool | None = option(None, "ShapeNetPart: centre and scale each shape into the unit sphere")
    frame_seed: int | None = option(None, "simulated: seed of the frames (train / val / test seeds stay disjoint)")
    image_size: Any = option(None, "KITTI trees without image_2/: the camera image size [width, height]")


@dataclass
class TrainSection(_Section):
    """``train:``: optimiser, schedule, augmentation, evaluation, seed and device. A key left at
    None takes its user's default (the task's, the model's or the data set's), named in its line."""

    NAME = "train"

    epochs: int | None = option(None, "length of training (required to train; 1 for training-free models)")
    batch_size: int | None = option(None, "clouds (frames) per step, over all ranks (required)")
    optimizer: str = option("sgd", "sgd (with momentum), adam or adamw")
    lr: float | None = option(None, "learning rate (required to train)")
    momentum: float = option(0.9, "SGD momentum")
    weight_decay: float = option(0.0, "weight decay of the optimiser")
    scheduler: str = option("cosine", "cosine (to min_lr) or step (step_size epochs, factor gamma)")
    min_lr: float = option(0.0, "learning rate at the end of the cosine schedule")
    warmup_epochs: float = option(0.0, "cosine: linear warm-up over this many epochs (fractions allowed)")
    schedule_per: str = option("epoch", "cosine schedule stepped once per epoch or once per step")
    grad_clip: float | None = option(None, "clip the gradients' global L2 norm to this value (none: off)")
    step_size: int = option(40, "step schedule: epochs between decays")
    gamma: float = option(0.5, "step schedule: factor of each decay")
    label_smoothing: float | None = option(None, "label smoothing eps (default 0.2 classification, 0 segmentation)")
    augment: list = option([], "training augmentations in order: scale_translate, rotate_z, jitter, shuffle "
                               "(shapes); flip, rotate, scale (scenes)")
    scale_range: list | None = option(None, "scale range of scale_translate ([2/3, 3/2]) or scene scale ([0.95, 1.05])")
    translate_range: float = option(0.2, "shift bound of scale_translate, per axis")
    rotate_degrees: float = option(180.0, "rotate_z: angle bound in degrees about the up axis")
    jitter_sigma: float = option(0.01, "jitter: standard deviation of the Gaussian noise on xyz")
    jitter_clip: float = option(0.05, "jitter: bound of the noise, per coordinate")
    rotate_range: float = option(math.pi / 4, "scene rotate: angle bound in radians about z")
    voting: int = option(0, "test-time voting rounds of the final test evaluation (classification)")
    miou_protocol: str = option("pointnet2", "part mIoU protocol: pointnet2 or release")
    gamma_grid: list | None = option(None, "Point-NN: similarity sharpness values tried on the val split")
    seed: int = option(0, "seeds Python, NumPy and torch, data carving and augmentation")
    device: str = option("auto", "auto (CUDA when available), cpu, cuda or cuda:N")
    amp: str = option("off", "mixed precision on CUDA: off, bf16 or fp16 (ignored on a CPU)")
    sync_bn: bool = option(True, "synchronised batch norm across ranks in distributed training")
    find_unused_parameters: bool | None = option(None, "DDP's flag (default: model.keep_unused)")

    AMP = ("off", "bf16", "fp16")

    def __post_init__(self):
        if self.amp in (False, None):  # YAML reads a bare `off` as False
            self.amp = "off"
        self.amp = str(self.amp)
        if self.amp not in self.AMP:
            raise ValueError(f"train.amp={self.amp!r}; choose off, bf16 or fp16")

    def require(self, *names: str) -> None:
        """``ValueError`` naming the first of ``names`` left unset."""
        for name in names:
            if getattr(self, name) is None:
                raise ValueError(f"train.{name} is not set; give it in the config or as train.{name}=VALUE")


def unknown_key(section: str, key: str, valid, where: str = "") -> str:
    """The message for an unknown ``section.key``: the closest valid keys (difflib), else all."""
    name = f"{section}.{key}" if section else str(key)
    close = difflib.get_close_matches(str(key), list(valid), n=3, cutoff=0.6)
    full = [f"{section}.{k}" if section else k for k in (close or sorted(valid))]
    hint = f"did you mean {' or '.join(full)}?" if close else f"valid keys: {', '.join(full)}"
    what = "section" if not section else "key"
    return f"{where}unknown {what} {name}; {hint} (see docs/configuration.md)"


def model_keys(model: dict[str, Any], where: str = "") -> list[str]:
    """The valid ``model:`` keys for the model the section names."""
    name, models = model.get("name"), list_models()
    if name not in models:
        close = difflib.get_close_matches(str(name), models, n=3, cutoff=0.6)
        raise ValueError(f"{where}unknown model.name {name!r}; "
                         + (f"did you mean {' or '.join(close)}?" if close else f"choose one of {', '.join(models)}"))
    return ["name", *model_options(name)]


def section_keys(section: str, cfg: dict[str, Any], where: str = "") -> list[str]:
    """The valid keys of ``section`` in ``cfg`` (model keys depend on ``model.name``)."""
    if section == "model":
        return model_keys(cfg.get("model") or {}, where)
    return {"data": DataSection, "train": TrainSection}[section].keys()


def check_config(cfg: dict[str, Any], where: str = "") -> None:
    """``ValueError`` (prefixed by ``where``) for the first unknown section or key of ``cfg``."""
    for section in cfg:
        if section not in SECTIONS:
            raise ValueError(unknown_key("", section, SECTIONS, where))
    for section in SECTIONS:
        values = cfg.get(section)
        if values is None:
            continue
        if not isinstance(values, dict):
            raise ValueError(f"{where}the {section} section must be a mapping of keys, got {values!r}")
        valid = section_keys(section, cfg, where)
        for key in values:
            if key not in valid:
                raise ValueError(unknown_key(section, key, valid, where))
