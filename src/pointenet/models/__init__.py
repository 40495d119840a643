"""Whole networks, their registry and presets."""

from . import detector, pointenet, pointnn, scene  # noqa: F401  (register the models)
from .pretrained import list_pretrained, load_pretrained
from .registry import create_model, list_models, list_presets, load_preset, register_model

__all__ = ["create_model", "list_models", "list_presets", "list_pretrained", "load_pretrained", "load_preset",
           "register_model"]
