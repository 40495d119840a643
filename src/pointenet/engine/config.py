"""Experiment configuration: a preset or YAML file, then ``key=value`` overrides."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

from ..models.registry import load_preset

DEFAULT_PRESET = "synthetic"


def load_config(preset: str | None = None, file: str | None = None,
                overrides: list[str] = ()) -> dict[str, Any]:
    """The experiment config: ``file`` if given, else ``preset`` (default: the embedded synthetic
    job), with dotted ``key=value`` overrides applied (values parsed as YAML, e.g.
    ``train.epochs=5``, ``model.surface_neighbours=[16,8,null,null]``)."""
    if file is not None:
        path = Path(file)
        if not path.is_file():
            raise ValueError(f"config file {file} does not exist")
        try:
            cfg = yaml.safe_load(path.read_text())
        except yaml.YAMLError as err:
            raise ValueError(f"config file {file} is not valid YAML: {err}") from err
        if not isinstance(cfg, dict) or "model" not in cfg:
            raise ValueError(f"config file {file} must be a mapping with a 'model' section")
    else:
        cfg = load_preset(preset or DEFAULT_PRESET)
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        apply_override(cfg, item)
    return cfg


def apply_override(cfg: dict[str, Any], item: str) -> None:
    """Set ``cfg[a][b] = value`` for ``item = "a.b=value"`` (in place)."""
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise ValueError(f"override {item!r} is not of the form key=value (e.g. train.epochs=10)")
    parts = key.split(".")
    if len(parts) == 1:
        parts = [_section_of(cfg, key), key]
    node = cfg
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ValueError(f"override {item!r}: {p!r} is not a section")
    try:
        node[parts[-1]] = yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ValueError(f"override {item!r}: cannot parse the value: {err}") from err


def _section_of(cfg: dict[str, Any], key: str) -> str:
    hits = [s for s, v in cfg.items() if isinstance(v, dict) and key in v]
    if len(hits) != 1:
        where = "several sections" if hits else "no section"
        raise ValueError(f"override key {key!r} is in {where}; write it as section.key (e.g. train.{key})")
    return hits[0]
