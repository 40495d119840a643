"""Experiment configuration: a preset or YAML file, then ``key=value`` overrides, every key
checked against the declared sections (:mod:`pointenet.engine.sections`)."""

from __future__ import annotations

import copy
import difflib
from pathlib import Path
from typing import Any

import yaml

from ..models.registry import load_preset
from .sections import SECTIONS, check_config, section_keys

DEFAULT_PRESET = "synthetic"


def load_config(preset: str | None = None, file: str | None = None,
                overrides: list[str] = ()) -> dict[str, Any]:
    """The experiment config: ``file`` if given, else ``preset`` (default: the embedded synthetic
    job), with dotted ``key=value`` overrides applied (values parsed as YAML, e.g.
    ``train.epochs=5``, ``model.surface_neighbours=[16,8,null,null]``).

    An unknown section or key, in the file or in an override, is a ``ValueError`` naming it and
    the closest valid keys."""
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
    check_config(cfg, f"config file {file}: " if file is not None else f"preset {preset or DEFAULT_PRESET}: ")
    for item in overrides:
        apply_override(cfg, item)
        check_config(cfg, f"override {item!r}: ")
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
    """The section of a bare override key: the one section that holds it, else the one that
    declares it."""
    hits = [s for s, v in cfg.items() if isinstance(v, dict) and key in v]
    if not hits:
        hits = [s for s in SECTIONS if key in _declared(cfg, s)]
    if len(hits) == 1:
        return hits[0]
    if hits:
        raise ValueError(f"override key {key!r} is in several sections ({', '.join(hits)}); "
                         f"write it as section.key (e.g. {hits[0]}.{key})")
    pairs = [(s, k) for s in SECTIONS for k in _declared(cfg, s)]
    close = difflib.get_close_matches(key, [k for _, k in pairs], n=3, cutoff=0.6)
    names = [f"{s}.{k}" for s, k in pairs if k in close]
    hint = f"; did you mean {' or '.join(names)}?" if names else ""
    raise ValueError(f"override key {key!r} is in no section{hint} (keys are written section.key=value)")


def _declared(cfg: dict[str, Any], section: str) -> list[str]:
    try:
        return section_keys(section, cfg)
    except ValueError:  # no valid model name: model keys unknown
        return []
