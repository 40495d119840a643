"""Shape classification: the batch, the loss, augmentation, evaluation (OA / mAcc) and voting."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..data.transforms import augment, perturb_points, rotate_z, scale_translate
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


VOTE_KINDS = ("scale", "rotate", "resample")
VOTE_SCALE = (0.8, 1.25)  # the authors' voting scales (anisotropic, no shift)
VOTE_DEGREES = 15.0  # rotation votes about the up axis z: uniform in [-15, 15] degrees


def vote_views(points: torch.Tensor, n_points: int, voting: int, kinds: tuple[str, ...] = ("scale",),
               generator: torch.Generator | None = None) -> torch.Tensor:
    """The clouds a vote averages over, stacked view-major: ``[B, N, C]`` -> ``[(voting + 1) B, n, C]``.

    View 0 is the first ``n = min(n_points, N)`` points as given (the unvoted pass). Each further view
    applies every kind in ``kinds`` with fresh randomness: ``resample`` a random subset of ``n`` of
    the ``N`` given points (a new sampling of the shape when the loader reads more points than the
    model takes, e.g. ``eval --points 1024``), ``rotate`` a rotation about z within
    ``VOTE_DEGREES``, ``scale`` the authors' anisotropic scaling within ``VOTE_SCALE``.
    """
    unknown = set(kinds) - set(VOTE_KINDS)
    if unknown:
        raise ValueError(f"unknown vote kind(s) {sorted(unknown)}; choose from {', '.join(VOTE_KINDS)}")
    B, N, _ = points.shape
    n = min(n_points, N)
    views = [points[:, :n]]
    for _ in range(voting):
        v = points
        if "resample" in kinds:
            idx = torch.rand(B, N, generator=generator).argsort(1)[:, :n].to(points.device)
            v = torch.gather(v, 1, idx.unsqueeze(-1).expand(-1, -1, v.shape[-1]))
        else:
            v = v[:, :n]
        if "rotate" in kinds:
            v = rotate_z(v, generator, VOTE_DEGREES)
        if "scale" in kinds:
            v = scale_translate(v, generator, VOTE_SCALE, 0.0)
        views.append(v)
    return torch.cat(views)


@torch.no_grad()
def predict_logits(model: nn.Module, points: torch.Tensor, voting: int = 0,
                   generator: torch.Generator | None = None, kinds: tuple[str, ...] = ("scale",),
                   max_batch: int = 64) -> torch.Tensor:
    """Eval-mode logits ``[B, C]`` of ``points [B, N, C_in]``: the model's pass over the first
    ``model.num_points`` points or, with ``voting > 0``, the mean logits over the ``voting + 1``
    views of :func:`vote_views` (the default ``kinds=("scale",)`` votes as the authors' release).
    All views run as one batch (in chunks of at most ``max(B, max_batch)`` clouds), so a vote costs
    less than ``voting + 1`` separate passes at small batch sizes."""
    B = points.shape[0]
    views = vote_views(points, getattr(model, "num_points", points.shape[1]), voting, kinds, generator)
    step = max(B, max_batch)
    logits = torch.cat([model(views[i:i + step]) for i in range(0, len(views), step)])
    return logits.view(voting + 1, B, -1).mean(0)


@torch.no_grad()
def predict_probabilities(models: list[nn.Module], points: torch.Tensor, voting: int = 0,
                          generator: torch.Generator | None = None,
                          kinds: tuple[str, ...] = ("scale",)) -> torch.Tensor:
    """Class probabilities ``[B, C]``: the mean over an ensemble of ``models`` of the softmax of each
    model's (voted) logits. With one model the argmax equals that of :func:`predict_logits`."""
    probs = [predict_logits(m, points, voting, generator, kinds).softmax(-1) for m in models]
    return torch.stack(probs).mean(0)


@torch.no_grad()
def evaluate(model: nn.Module | list[nn.Module], loader, dataset, voting: int = 0, seed: int = 0,
             progress: bool = False, vote_kinds: tuple[str, ...] = ("scale",),
             perturb: tuple[str, ...] = (), **_) -> dict[str, Any]:
    """OA and mAcc of ``model`` (or the ensemble of a list of models) over ``loader``; returns
    ``dict(oa, macc, confusion)``. ``perturb`` names :func:`~pointenet.data.transforms.perturb`
    kinds applied to each batch first (seeded by ``seed``; the validation protocol)."""
    from tqdm import tqdm

    models = model if isinstance(model, (list, tuple)) else [model]
    for m in models:
        m.eval()
    g = torch.Generator().manual_seed(seed)
    n_points = min(getattr(m, "num_points", 1 << 30) for m in models)
    preds, targets = [], []
    for batch in tqdm(loader, desc="eval", leave=False, disable=not progress):
        (points,) = to_model_device(models[0], batch["points"])
        if perturb:
            points = perturb_points(points, perturb, n_points, g)
        preds.append(predict_probabilities(models, points, voting, g, tuple(vote_kinds)).argmax(-1).cpu())
        targets.append(batch["label"])
    cm = confusion_matrix(torch.cat(preds), torch.cat(targets), dataset.num_classes)
    return {"oa": overall_accuracy(cm), "macc": mean_class_accuracy(cm), "confusion": cm}
