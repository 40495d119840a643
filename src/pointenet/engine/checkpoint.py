"""Checkpoints: written atomically, self-describing, loaded with clear errors."""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch

from .. import __version__
from ..models.registry import create_model

FORMAT = "pointenet-checkpoint-v1"

#: The entries of a checkpoint written by the trainer, and what each holds.
ENTRIES = {"task": "the task: classification, partseg or detection", "model_config": "the model's config",
           "config": "the experiment config", "model": "the weights (state dict)",
           "classes": "the class names", "categories": "the object categories",
           "parts_of_category": "the part ids of each category", "optimizer": "the optimiser state",
           "scheduler": "the schedule state", "epoch": "the epochs done", "best": "the best validation score",
           "rng": "the random states"}
#: The label entries a checkpoint of each task needs to predict on its own.
TASK_ENTRIES = {"classification": ("classes",), "partseg": ("categories", "parts_of_category"), "detection": ()}


def git_revision() -> str | None:
    """The git commit of the package source, when it is a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Write ``state`` (plus format, package version and git revision) to ``path`` atomically:
    a temporary file in the same folder, flushed, then renamed over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": __version__, "git": git_revision(), **state}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; ``ValueError`` naming the file when it
    is missing, truncated or not a pointenet checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt files
        raise ValueError(f"checkpoint {path} cannot be read (truncated or not a torch file): {err}") from err
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path} is not a pointenet checkpoint (format {FORMAT}): it holds a "
                         f"{type(ckpt).__name__}, not a mapping")
    if ckpt.get("format") != FORMAT:
        found = f"its format tag is {ckpt['format']!r}" if "format" in ckpt else "it has no format tag"
        raise ValueError(f"{path} is not a pointenet checkpoint (format {FORMAT}): {found}")
    return ckpt


def require(ckpt: dict[str, Any], path: str | Path, *keys: str) -> None:
    """``ValueError`` naming ``path`` and every entry of ``keys`` the checkpoint lacks."""
    missing = [k for k in keys if ckpt.get(k) is None]
    if missing:
        what = "; ".join(f"{k!r} ({ENTRIES.get(k, 'required')})" for k in missing)
        raise ValueError(f"checkpoint {path} is incomplete: it has no {what}")


def check_for_inference(ckpt: dict[str, Any], path: str | Path) -> None:
    """``ValueError`` naming ``path`` unless the checkpoint holds what ``eval`` / ``predict`` /
    ``export`` need: its task, configs, weights and the labels of its task."""
    require(ckpt, path, "task", "model_config", "config", "model")
    if ckpt["task"] not in TASK_ENTRIES:
        raise ValueError(f"checkpoint {path}: unknown task {ckpt['task']!r} (known: {', '.join(TASK_ENTRIES)})")
    require(ckpt, path, *TASK_ENTRIES[ckpt["task"]])
    sections = ckpt["config"]
    missing = [s for s in ("data", "train") if not isinstance(sections, dict) or not isinstance(sections.get(s), dict)]
    if missing:
        raise ValueError(f"checkpoint {path}: its 'config' (the experiment config) has no "
                         f"{' or '.join(missing)} section")


def error_detail(err: BaseException) -> str:
    """The telling line of a loading error (torch's state-dict errors put it second)."""
    lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
    return (lines[1] if len(lines) > 1 else lines[0]) if lines else type(err).__name__


def model_from_checkpoint(ckpt: dict[str, Any], path: str | Path = "checkpoint") -> torch.nn.Module:
    """Rebuild the model from the checkpoint's own config and load its weights (eval mode);
    ``ValueError`` naming ``path`` when either is missing or they do not fit."""
    require(ckpt, path, "model_config", "model")
    if not isinstance(ckpt["model_config"], dict) or "name" not in ckpt["model_config"]:
        raise ValueError(f"checkpoint {path}: its 'model_config' is not a model config (a mapping with a name)")
    spec = dict(ckpt["model_config"])
    try:
        model = create_model(spec.pop("name"), **spec)
    except ValueError as err:
        raise ValueError(f"checkpoint {path}: its 'model_config' does not build a model: {err}") from err
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{path}: the weights do not fit the model it describes (written by pointenet "
                         f"{ckpt.get('version')}, this is {__version__}): {error_detail(err)}") from err
    return model.eval()


def slim_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """Copy of a checkpoint for shipping: weights, config, labels and best metrics only (no
    optimiser, scheduler or RNG state), with the data root removed from the config so that no
    machine-specific path travels with it (``eval`` then needs ``--data``)."""
    ckpt = load_checkpoint(src)
    keep = {k: ckpt[k] for k in ("task", "model_config", "config", "model", "classes", "categories",
                                  "parts_of_category", "best", "epoch", "history") if k in ckpt}
    cfg = dict(keep["config"], data=dict(keep["config"].get("data", {})))
    cfg["data"]["spec"] = str(cfg["data"].get("spec", "")).partition(":")[0]
    keep["config"] = cfg
    save_checkpoint(dst, keep)
    return Path(dst)


def shipped_models() -> list[str]:
    """Names of the checkpoints shipped in the package (``pointenet/weights/*.pt``)."""
    from importlib import resources

    root = resources.files("pointenet") / "weights"
    if not root.is_dir():
        return []
    return sorted(p.name[:-3] for p in root.iterdir() if p.name.endswith(".pt"))


def open_model(checkpoint: str | None, shipped: str | None = None) -> tuple[torch.nn.Module, dict[str, Any], str]:
    """``(model in eval mode, checkpoint dict, display name)`` from a checkpoint path or the name of
    a shipped model."""
    if shipped is not None:
        from importlib import resources

        if shipped not in shipped_models():
            raise ValueError(f"no shipped model {shipped!r}; available: {', '.join(shipped_models()) or 'none'}")
        with resources.as_file(resources.files("pointenet") / "weights" / f"{shipped}.pt") as path:
            ckpt = load_checkpoint(path)
        check_for_inference(ckpt, shipped)
        return model_from_checkpoint(ckpt, shipped), ckpt, shipped
    ckpt = load_checkpoint(checkpoint)
    check_for_inference(ckpt, checkpoint)
    return model_from_checkpoint(ckpt, checkpoint), ckpt, str(checkpoint)
