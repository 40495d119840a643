"""Model registry and presets: ``create_model("pointenet-cls", preset="modelnet40")``.

Presets are YAML files shipped in ``pointenet/configs/``; each holds a ``model:`` section (the
registered model name and its keyword arguments) and the training recipe.
"""

from __future__ import annotations

from importlib import resources
from typing import Any, Callable

import dataclasses
import inspect

import yaml
from torch import nn

_MODELS: dict[str, Callable[..., nn.Module]] = {}
_TASKS: dict[str, str | None] = {}


def register_model(name: str, task: str | None = None):
    """Class decorator adding a model to the registry under ``name``; ``task`` is what
    ``pointenet train`` trains it for (``classification``, ``partseg`` or ``detection``; None: a
    building block that is not trained on its own)."""
    def wrap(cls):
        _MODELS[name] = cls
        _TASKS[name] = task
        return cls
    return wrap


def list_models() -> list[str]:
    return sorted(_MODELS)


def model_task(name: str) -> str | None:
    """The task a registered model is trained for (None: not trainable on its own)."""
    if name not in _MODELS:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(list_models())}")
    return _TASKS[name]


#: Fields of :class:`~pointenet.nn.mge.StageConfig` that MGE sets stage by stage (from the model's
#: per-stage lists and its widths), hence no ``model:`` keys of their own.
_PER_STAGE = ("in_dim", "out_dim", "blocks", "surface_neighbours")


def model_options(name: str) -> dict[str, Any]:
    """The ``model:`` keys of a registered model with their defaults: its constructor's keyword
    arguments, and, where it passes ``**stage_kwargs`` on to every MGE stage, the fields of
    :class:`~pointenet.nn.mge.StageConfig` (``inspect.Parameter.empty``: no default)."""
    from ..nn import StageConfig

    if name not in _MODELS:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(list_models())}")
    options: dict[str, Any] = {}
    for p in inspect.signature(_MODELS[name]).parameters.values():
        if p.kind is inspect.Parameter.VAR_KEYWORD and p.name == "stage_kwargs":
            options.update((f.name, f.default) for f in dataclasses.fields(StageConfig) if f.name not in _PER_STAGE)
        elif p.kind is not inspect.Parameter.VAR_KEYWORD:
            options[p.name] = p.default
    return options


def list_presets() -> list[str]:
    """Names of the shipped presets (the YAML files of ``pointenet/configs``)."""
    root = resources.files("pointenet") / "configs"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def load_preset(name: str) -> dict[str, Any]:
    """The full preset (model, data and training sections) as a dict."""
    if name not in list_presets():
        raise ValueError(f"unknown preset {name!r}; available: {', '.join(list_presets())}")
    text = (resources.files("pointenet") / "configs" / f"{name}.yaml").read_text()
    return yaml.safe_load(text)


def create_model(name: str | None = None, preset: str | None = None, **kwargs) -> nn.Module:
    """Build a registered model from a preset, keyword arguments, or both (kwargs win).

    ``create_model(preset="modelnet40")`` takes the model name from the preset. Shipped weights:
    :func:`~pointenet.models.pretrained.load_pretrained`.
    """
    args: dict[str, Any] = {}
    if preset is not None:
        spec = dict(load_preset(preset)["model"])
        preset_name = spec.pop("name")
        if name is not None and name != preset_name:
            raise ValueError(f"preset {preset!r} is for model {preset_name!r}, not {name!r}")
        name, args = preset_name, spec
    if name not in _MODELS:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(list_models())}")
    args.update(kwargs)
    try:
        return _MODELS[name](**args)
    except TypeError as err:
        raise ValueError(f"bad arguments for model {name!r}: {err}") from err
