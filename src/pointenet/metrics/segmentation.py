"""Part-segmentation metrics: per-shape part IoU, instance mIoU and class mIoU (ShapeNetPart).

The IoU of part ``p`` on one shape is ``|pred == p and target == p| / |pred == p or target == p|``
over its points, and a shape's IoU is the mean over the parts of its category. Two published
protocols differ only for parts that do not occur in the shape's target:

* ``"pointnet2"`` (PointNet / PointNet++ evaluation, the usual one): a part absent from both the
  target and the prediction counts IoU 1; a part absent from the target but predicted counts 0.
  The mean is over *all* the category's parts.
* ``"release"`` (the released PointeNet / PointMLP code): parts absent from the target are
  skipped; the mean is over the parts present in the target only (so predicting an absent part
  lowers only the IoUs of the parts whose points it takes).

Instance mIoU (``inst_miou``) is the mean of the shape IoUs over all shapes; class mIoU
(``cls_miou``) the mean over categories (those with at least one shape) of their shapes' mean.
"""

from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["PROTOCOLS", "shape_ious", "batch_shape_ious", "restrict_to_category", "IoUAccumulator"]

PROTOCOLS = ("pointnet2", "release")


def _check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown IoU protocol {protocol!r}; expected one of {PROTOCOLS}")
    return protocol


def batch_shape_ious(pred: torch.Tensor, target: torch.Tensor, parts: torch.Tensor,
                     protocol: str = "pointnet2") -> torch.Tensor:
    """Per-shape mean part IoU of a batch.

    Args:
        pred: int64 ``[B, N]`` predicted global part ids.
        target: int64 ``[B, N]`` ground-truth global part ids.
        parts: int64 ``[B, K]`` the parts of each shape's category, padded with ``-1``.
        protocol: ``"pointnet2"`` or ``"release"`` (see the module docstring).

    Returns:
        float64 ``[B]``. Under ``"release"`` a shape whose target holds none of its parts raises.
    """
    _check_protocol(protocol)
    if pred.shape != target.shape or pred.dim() != 2 or parts.dim() != 2 or len(parts) != len(pred):
        raise ValueError(f"expected pred, target [B, N] and parts [B, K]; got {list(pred.shape)}, "
                         f"{list(target.shape)} and {list(parts.shape)}")
    valid = parts >= 0
    p = pred[:, :, None] == parts[:, None, :]  # [B, N, K]
    t = target[:, :, None] == parts[:, None, :]
    inter, union = (p & t).sum(1).double(), (p | t).sum(1).double()
    if protocol == "pointnet2":
        iou = torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))
        keep = valid
    else:
        iou, keep = inter / union.clamp(min=1), valid & (t.sum(1) > 0)
        if not keep.any(1).all():
            raise ValueError("protocol 'release': a shape's target holds none of its category's parts")
    return (iou * keep).sum(1) / keep.sum(1).clamp(min=1)


def shape_ious(pred: torch.Tensor, target: torch.Tensor, parts: Sequence[int],
               protocol: str = "pointnet2") -> float:
    """Mean IoU of one shape over its category's ``parts``.

    Args:
        pred: int64 ``[N]`` predicted global part ids of the shape's points.
        target: int64 ``[N]`` their ground-truth global part ids.
        parts: the global part ids of the shape's category.
        protocol: ``"pointnet2"`` (default; a part absent from both target and prediction
            counts 1, mean over all ``parts``) or ``"release"`` (parts absent from the target
            are skipped, mean over the parts present in the target).
    """
    if pred.dim() != 1:
        raise ValueError(f"pred and target must be [N], got {list(pred.shape)}")
    table = torch.as_tensor(list(parts), dtype=torch.long)[None]
    return float(batch_shape_ious(pred.long().cpu()[None], target.long().cpu()[None], table, protocol)[0])


def _padded_table(parts_of_category: Sequence[Sequence[int]]) -> torch.Tensor:
    """int64 ``[C, K]``: row ``c`` the parts of category ``c``, padded with ``-1`` to the longest."""
    width = max(len(p) for p in parts_of_category)
    return torch.tensor([list(p) + [-1] * (width - len(p)) for p in parts_of_category], dtype=torch.long)


def restrict_to_category(logits: torch.Tensor, category: torch.Tensor,
                         parts_of_category: Sequence[Sequence[int]]) -> torch.Tensor:
    """Argmax over each shape's own category's parts only.

    Args:
        logits: float ``[B, N, P]`` scores over all ``P`` global parts.
        category: int64 ``[B]`` category id of each shape.
        parts_of_category: per category, its list of global part ids (all ``< P``).

    Returns:
        int64 ``[B, N]`` global part ids, each one of its shape's category's parts (whatever the
        other logits hold, ``inf`` and ``nan`` included).
    """
    B, N, _ = logits.shape
    parts = _padded_table(parts_of_category).to(logits.device)[category.long()]  # [B, K]
    scores = logits.gather(-1, parts.clamp(min=0)[:, None, :].expand(B, N, -1))
    best = scores.masked_fill((parts < 0)[:, None, :], float("-inf")).argmax(-1)  # [B, N] in [0, K)
    return parts.gather(1, best)


class IoUAccumulator:
    """Accumulates part-segmentation results over batches (ShapeNetPart style evaluation).

    Args:
        parts_of_category: per category, its list of global part ids.
        category_names: names used as keys of ``per_category`` (default ``"0"``, ``"1"``, ...).
        protocol: ``"pointnet2"`` or ``"release"`` (see :func:`shape_ious`).
    """

    def __init__(self, parts_of_category: Sequence[Sequence[int]],
                 category_names: Sequence[str] | None = None, protocol: str = "pointnet2"):
        self.protocol = _check_protocol(protocol)
        self.parts_of_category = [list(p) for p in parts_of_category]
        count = len(self.parts_of_category)
        names = [str(c) for c in range(count)] if category_names is None else list(category_names)
        if len(names) != count:
            raise ValueError(f"{len(names)} category names for {count} categories")
        self.category_names = names
        self._table = _padded_table(self.parts_of_category)
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated so far."""
        self._ious: list[torch.Tensor] = []
        self._cats: list[torch.Tensor] = []
        self._correct = self._total = 0

    def update(self, pred: torch.Tensor, target: torch.Tensor, category: torch.Tensor) -> None:
        """Add a batch: ``pred``, ``target`` int64 ``[B, N]`` global part ids, ``category`` int64 ``[B]``."""
        pred, target, category = pred.long().cpu(), target.long().cpu(), category.long().cpu().reshape(-1)
        if len(category) != len(pred) or category.min() < 0 or category.max() >= len(self._table):
            raise ValueError(f"category must be [B] ids in [0, {len(self._table)}), got {category.tolist()}")
        self._ious.append(batch_shape_ious(pred, target, self._table[category], self.protocol))
        self._cats.append(category)
        self._correct += int((pred == target).sum())
        self._total += target.numel()

    def compute(self) -> dict[str, object]:
        """``dict(inst_miou, cls_miou, per_category={name: miou}, accuracy)``, floats in [0, 1].

        ``per_category`` lists only categories with at least one shape; all values are 0.0 (and
        ``per_category`` empty) before any update.
        """
        if not self._ious:
            return {"inst_miou": 0.0, "cls_miou": 0.0, "per_category": {}, "accuracy": 0.0}
        ious, cats = torch.cat(self._ious), torch.cat(self._cats)
        per_category = {self.category_names[c]: float(ious[cats == c].mean()) for c in cats.unique().tolist()}
        return {"inst_miou": float(ious.mean()),
                "cls_miou": sum(per_category.values()) / len(per_category),
                "per_category": per_category,
                "accuracy": self._correct / self._total if self._total else 0.0}
