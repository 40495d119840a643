"""The model source of ``eval`` and ``predict``: checkpoints (several: an ensemble) or a shipped model."""

from __future__ import annotations


def add_model_source(p) -> None:
    """``--checkpoint CKPT`` (repeatable) or ``--model NAME``, exactly one of the two."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", action="append", help="a best.pt / last.pt file; repeat it for the "
                     "ensemble of several classifiers (mean of their class probabilities)")
    src.add_argument("--model", help="a shipped model, e.g. modelnet10")


def open_models(args) -> list[tuple]:
    """``[(model in eval mode, checkpoint dict, display name), ...]``, one per ``--checkpoint`` or
    the shipped ``--model``; an ensemble's members must share the task and the classes."""
    from ..engine.checkpoint import open_model

    opened = [open_model(c, None) for c in args.checkpoint] if args.checkpoint else [open_model(None, args.model)]
    first = opened[0][1]
    for _, ckpt, name in opened[1:]:
        if ckpt.get("task") != first.get("task") or ckpt.get("classes") != first.get("classes"):
            raise ValueError(f"{name}: an ensemble needs checkpoints of one task with the same classes")
    return opened
