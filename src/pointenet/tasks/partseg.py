"""Part segmentation: the batch, the loss, augmentation and part mIoU evaluation (both protocols)."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..data.transforms import augment
from ..metrics.segmentation import IoUAccumulator, restrict_to_category
from .common import to_model_device

PRIMARY = "inst_miou"
LOG_METRICS = ("inst_miou", "cls_miou", "accuracy")


def model_args(dataset) -> dict[str, Any]:
    """Model arguments that come from the data set."""
    return {"num_parts": dataset.num_parts, "num_categories": dataset.num_categories}


def dataset_info(dataset) -> dict[str, Any]:
    """What a checkpoint must remember of its training data to predict on its own."""
    return {"categories": list(dataset.categories), "parts_of_category": [list(p) for p in dataset.parts_of_category]}


def training_loss(model: nn.Module, batch: dict, train_cfg: dict[str, Any], generator: torch.Generator,
                  rows: slice = slice(None)) -> tuple[torch.Tensor, int, int]:
    """Cross-entropy over all points of a batch, with the number of correct points and points.

    The whole batch is augmented, then only ``rows`` of it are used (a rank's share of a global
    batch in distributed training)."""
    points, seg, category = to_model_device(model, batch["points"], batch["seg"], batch["category"])
    points, seg = augment(points, train_cfg, generator, seg)
    points, seg, category = points[rows], seg[rows], category[rows]
    logits = model(points, category)  # [B, N, P]
    loss = nn.functional.cross_entropy(logits.flatten(0, 1), seg.flatten(),
                                       label_smoothing=float(train_cfg.get("label_smoothing", 0.0)))
    return loss, int((logits.argmax(-1) == seg).sum()), seg.numel()


@torch.no_grad()
def evaluate(model: nn.Module, loader, dataset, protocol: str = "pointnet2", progress: bool = False,
             **_) -> dict[str, Any]:
    """Instance and class mIoU with the argmax restricted to each shape's category's parts.

    ``protocol="pointnet2"`` (default): a part absent from both ground truth and prediction counts
    IoU 1; ``"release"``: parts absent from the ground truth are skipped (the authors' code).
    """
    from tqdm import tqdm

    model.eval()
    acc = IoUAccumulator(dataset.parts_of_category, dataset.categories, protocol)
    for batch in tqdm(loader, desc="eval", leave=False, disable=not progress):
        points, category = to_model_device(model, batch["points"], batch["category"])
        logits = restrict_to_category(model(points, category), category, dataset.parts_of_category)
        acc.update(logits.cpu(), batch["seg"], batch["category"])
    return acc.compute()
