"""Shipped weights as ready models: ``load_pretrained("modelnet10")``.

The package ships checkpoints in ``pointenet/weights/``; each holds its model's config, weights and
labels. :func:`load_pretrained` rebuilds the network from that config, loads the weights, puts it
in eval mode and attaches the labels, so that ``model.classes[int(logits.argmax(-1))]`` names a
prediction.
"""

from __future__ import annotations

from torch import nn

LABELS = ("classes", "categories", "parts_of_category")  # checkpoint keys attached to the model


def list_pretrained() -> list[str]:
    """Names accepted by :func:`load_pretrained` (the shipped checkpoints)."""
    from ..engine.checkpoint import shipped_models  # engine sits above models: imported on use

    return shipped_models()


def load_pretrained(name: str, **kwargs) -> nn.Module:
    """The shipped model ``name`` in eval mode, with its labels as attributes.

    ``model.classes`` (class names, index = logit column) for a classifier; ``model.categories``
    and ``model.parts_of_category`` for a part segmenter; ``model.task`` in every case. The
    architecture comes from the checkpoint, so no model arguments are accepted (``ValueError``),
    nor an unknown ``name`` (``ValueError`` listing the available ones).
    """
    from ..engine.checkpoint import open_model

    available = list_pretrained()
    if name not in available:
        raise ValueError(f"no pretrained model {name!r}; available: {', '.join(available) or 'none'}")
    if kwargs:
        raise ValueError(f"pretrained model {name!r} is built from its checkpoint's config; "
                         f"it takes no model arguments (got {', '.join(sorted(kwargs))})")
    model, ckpt, _ = open_model(None, name)
    for key in LABELS:
        if key in ckpt:
            setattr(model, key, ckpt[key])
    model.task = ckpt.get("task")
    return model.eval()
