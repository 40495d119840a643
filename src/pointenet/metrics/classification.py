"""Classification metrics: overall accuracy (OA) and class-mean accuracy (mAcc)."""

from __future__ import annotations

import torch


def confusion_matrix(pred: torch.Tensor, target: torch.Tensor, num_classes: int) -> torch.Tensor:
    """``[C, C]`` int64 counts, rows = true class, columns = predicted class.

    Args: pred, target: ``[M]`` int64 class ids in ``[0, num_classes)``.
    """
    pred, target = pred.reshape(-1).long().cpu(), target.reshape(-1).long().cpu()
    if pred.shape != target.shape:
        raise ValueError(f"pred {list(pred.shape)} and target {list(target.shape)} differ")
    return torch.bincount(target * num_classes + pred, minlength=num_classes ** 2).reshape(num_classes, num_classes)


def overall_accuracy(cm: torch.Tensor) -> float:
    """Fraction of correct predictions (OA)."""
    total = int(cm.sum())
    return float(cm.diag().sum()) / total if total else 0.0


def mean_class_accuracy(cm: torch.Tensor) -> float:
    """Mean over the classes present in the targets of their recall (mAcc)."""
    support = cm.sum(1)
    present = support > 0
    if not present.any():
        return 0.0
    return float((cm.diag()[present].double() / support[present]).mean())


def per_class_accuracy(cm: torch.Tensor) -> list[float | None]:
    """Recall of each class, ``None`` for classes absent from the targets."""
    support = cm.sum(1)
    return [float(cm[i, i]) / int(support[i]) if support[i] else None for i in range(cm.shape[0])]
