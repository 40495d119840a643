"""Shape classification: the batch, the loss, augmentation, evaluation (OA / mAcc) and voting."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..data.transforms import augment, scale_translate
from ..metrics import confusion_matrix, mean_class_accuracy, overall_accuracy
from .common import to_model_device

PRIMARY = "oa"
LOG_METRICS = ("oa", "macc")


def model_args(dataset) -> dict[str, Any]:
    """Model arguments that come from the data set."""
    return {"num_classes": dataset.num_classes}


def dataset_info(dataset) -> dict[str, Any]:
    """What a checkpoint must remember of its training data to predict on its own."""
    return {"classes": list(dataset.classes)}


def smoothed_cross_entropy(logits: torch.Tensor, target: torch.Tensor, eps: float = 0.2) -> torch.Tensor:
    """Label-smoothing cross-entropy of the authors' release: the true class gets ``1 - eps``, each
    other class ``eps / (C - 1)``. ``logits [B, C]``, ``target [B]`` -> scalar."""
    if eps == 0:
        return nn.functional.cross_entropy(logits, target)
    C = logits.shape[-1]
    soft = torch.full_like(logits, eps / (C - 1)).scatter_(-1, target.unsqueeze(-1), 1.0 - eps)
    return -(soft * logits.log_softmax(-1)).sum(-1).mean()


def training_loss(model: nn.Module, batch: dict, train_cfg: dict[str, Any], generator: torch.Generator,
                  rows: slice = slice(None)) -> tuple[torch.Tensor, int, int]:
    """Loss of one training batch, with the number of correct predictions and the batch size.

    The whole batch is augmented, then only ``rows`` of it are used (a rank's share of a global
    batch in distributed training)."""
    points, label = to_model_device(model, batch["points"], batch["label"])
    (points,) = augment(points, train_cfg, generator)
    points, label = points[rows], label[rows]
    logits = model(points)
    loss = smoothed_cross_entropy(logits, label, float(train_cfg.get("label_smoothing", 0.2)))
    return loss, int((logits.argmax(-1) == label).sum()), len(label)


@torch.no_grad()
def predict_logits(model: nn.Module, points: torch.Tensor, voting: int = 0,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """Eval-mode logits ``[B, C]``; with ``voting > 0`` the mean over that many random anisotropic
    scalings (scale in [0.8, 1.25], no shift) plus the original, as the authors' release votes."""
    logits = model(points)
    for _ in range(voting):
        logits = logits + model(scale_translate(points, generator, (0.8, 1.25), 0.0))
    return logits / (voting + 1)


@torch.no_grad()
def evaluate(model: nn.Module, loader, dataset, voting: int = 0, seed: int = 0,
             progress: bool = False, **_) -> dict[str, Any]:
    """OA and mAcc of ``model`` over ``loader``; returns ``dict(oa, macc, confusion)``."""
    from tqdm import tqdm

    model.eval()
    g = torch.Generator().manual_seed(seed)
    preds, targets = [], []
    for batch in tqdm(loader, desc="eval", leave=False, disable=not progress):
        (points,) = to_model_device(model, batch["points"])
        preds.append(predict_logits(model, points, voting, g).argmax(-1).cpu())
        targets.append(batch["label"])
    cm = confusion_matrix(torch.cat(preds), torch.cat(targets), dataset.num_classes)
    return {"oa": overall_accuracy(cm), "macc": mean_class_accuracy(cm), "confusion": cm}
