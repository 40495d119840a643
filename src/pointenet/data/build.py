"""A config's data split: the ``data`` section (and the seed) turned into a data set."""

from __future__ import annotations

from typing import Any

from torch.utils.data import Dataset

from .spec import build_dataset

#: Points per cloud when neither ``data.num_points`` nor ``model.num_points`` is given.
DEFAULT_NUM_POINTS = 1024


def points_per_cloud(cfg: dict[str, Any]) -> int:
    """``data.num_points``, else ``model.num_points``, else :data:`DEFAULT_NUM_POINTS`."""
    model = cfg.get("model") or {}
    return int((cfg.get("data") or {}).get("num_points", model.get("num_points", DEFAULT_NUM_POINTS)))


def data_options(data_cfg: dict[str, Any]) -> dict[str, Any]:
    """The loader options of a config's ``data`` section (everything but ``spec`` and ``num_points``)."""
    return {k: v for k, v in data_cfg.items() if k not in ("spec", "num_points")}


def build_split(cfg: dict[str, Any], split: str, spec: str | None = None) -> Dataset:
    """The ``split`` (``train``, ``val`` or ``test``) of the config's data set, or of ``spec``
    (e.g. ``--data`` of ``pointenet eval``) with the config's loader options, seeded by
    ``train.seed`` (default 0)."""
    d = cfg.get("data") or {}
    if spec is None and "spec" not in d:
        raise ValueError("the config has no data.spec (the data set, as --data SPEC)")
    seed = int((cfg.get("train") or {}).get("seed", 0))
    return build_dataset(spec or d["spec"], split, points_per_cloud(cfg), seed=seed, **data_options(d))
