"""Whole networks, their registry and presets."""

from . import pointenet, pointnn, pointrcnn, scene  # noqa: F401  (register the models)
from .registry import create_model, list_models, list_presets, load_preset, register_model

__all__ = ["create_model", "list_models", "list_presets", "load_preset", "register_model"]
