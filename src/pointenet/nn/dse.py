"""Distance-aware Semantic Enhancement (DSE, §3.5) and its losses (eq. 8).

DSE runs on the per-point geometric features ``f^g`` of a scene-level MGE:

- a *segmentation branch* of four fully connected layers (three linear + BN + ReLU, then a
  linear to one logit) and a sigmoid gives each point's foreground probability ``p``; the output
  of the third layer is the semantic feature ``f^s`` handed to the detector;
- a *distance branch* of two fully connected layers and a softmax maps ``(|x|, |y|)`` of each
  point to a distance factor ``d in [0, 1]``: the softmax is over ``bins`` distance bins whose
  values run from ``d_min`` (at the sensor) to 1 (at ``max_range`` and beyond), and ``d`` is the
  expectation of the bin value under it. Two ways to train it (``distance_target`` of
  :func:`dse_loss`):

  - ``"range"`` (default): cross-entropy against the point's own planar range (a two-hot target
    whose expectation is exactly that range's value), with ``d`` detached in eq. 8. Eq. 8
    decreases monotonically as ``d`` shrinks, so a raw ``d`` trained through it collapses to its
    floor;
  - ``"learned"``: no range target; eq. 8 itself shapes ``d`` through its gradient, with ``d``
    rescaled to a fixed mean over the batch's points (:func:`normalised_distance`), which removes
    the collapse direction.

  ``docs/paper-notes.md``, section "Scene level", has the derivations and the other choices.

Losses, computed from logits in log space (finite values and gradients for any logit, for
``p_t -> 0`` and ``p_t -> 1``, and for ``d -> 0``):

- :func:`distance_focal_loss`: eq. 8, ``L = -d (1 - p_t)^(1/d) log p_t``;
- :func:`focal_loss`: the standard sigmoid focal loss ``-alpha_t (1 - p_t)^gamma log p_t``
  (Lin et al.), the "DSE without d" ablation.

``p_t`` is the probability given to the true class: ``p`` for a foreground point, ``1 - p`` for
background (the focal-loss convention; the paper's wording "probability of the positive class"
would make the loss ignore background points entirely).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .layers import LinearBN

REDUCTIONS = ("none", "mean", "sum")
NORMALISATIONS = ("positive", "mean")
#: How :func:`dse_loss` trains the distance branch: fitted to the range map, or shaped by eq. 8.
DISTANCE_TARGETS = ("range", "learned")

#: Smallest distance factor used inside eq. 8 (``1/d`` at most ``1e6``).
D_EPS = 1e-6


def _check_binary(targets: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if targets.shape != like.shape:
        raise ValueError(f"targets {list(targets.shape)} must have the shape of logits {list(like.shape)}")
    t = targets.to(like.dtype)
    if not ((t == 0) | (t == 1)).all():
        raise ValueError("focal-loss targets must be 0 (background) or 1 (foreground); "
                         "mask ignored points out before calling the loss")
    return t


def _log_pt(logits: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log p_t, log(1 - p_t))`` from logits, both by log-sigmoid (no ``log(0)``, no overflow)."""
    t = _check_binary(targets, logits)
    z_t = logits * (2 * t - 1)  # the logit of the true class
    return F.logsigmoid(z_t), F.logsigmoid(-z_t)


def _alpha_t(alpha: float | None, targets: torch.Tensor, like: torch.Tensor) -> torch.Tensor | float:
    if alpha is None or alpha < 0:
        return 1.0
    if not 0 <= alpha <= 1:
        raise ValueError(f"alpha must be in [0, 1] (or None / negative for no class weight), got {alpha}")
    t = targets.to(like.dtype)
    return alpha * t + (1 - alpha) * (1 - t)


def _reduce(loss: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return loss
    if reduction == "mean":
        return loss.mean()
    if reduction == "sum":
        return loss.sum()
    raise ValueError(f"unknown reduction {reduction!r}; choose one of {REDUCTIONS}")


def distance_focal_loss(logits: torch.Tensor, targets: torch.Tensor, d: torch.Tensor | float,
                        alpha: float | None = None, reduction: str = "mean",
                        eps: float = D_EPS) -> torch.Tensor:
    """Distance-aware focal loss, eq. 8: ``L = -alpha_t d (1 - p_t)^(1/d) log p_t``.

    The distance factor replaces the focal loss's ``gamma`` (by ``1/d``) and ``alpha`` (by the
    scale ``d``): far points (large ``d``) get a weaker focusing exponent and a larger weight.
    Computed as ``-d * exp(logsigmoid(-z_t) / d) * logsigmoid(z_t)`` with ``z_t`` the logit of the
    true class and ``d`` clamped below at ``eps``: the exponent is never positive, so the
    modulating factor is in ``[0, 1]`` and nothing overflows.

    Args:
        logits: ``[...]`` float foreground logits.
        targets: ``[...]`` 0 / 1 labels (any dtype), the shape of ``logits``.
        d: distance factor in ``[0, 1]``, broadcastable to ``logits`` (a tensor or a float).
            Pass it detached unless you mean to train ``d`` through this loss: that drives a
            raw ``d`` to 0, a normalised one (:func:`normalised_distance`) does not.
        alpha: optional class weight ``alpha`` for foreground, ``1 - alpha`` for background;
            ``None`` (default) is eq. 8 as written.
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        eps: lower clamp of ``d``.

    Returns:
        A scalar, or ``[...]`` for ``reduction="none"``.
    """
    log_pt, log_1m_pt = _log_pt(logits, targets)
    d = torch.as_tensor(d, dtype=logits.dtype, device=logits.device).clamp_min(eps)
    loss = -d * torch.exp(log_1m_pt / d) * log_pt
    return _reduce(loss * _alpha_t(alpha, targets, logits), reduction)


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, gamma: float = 2.0,
               alpha: float | None = 0.25, reduction: str = "mean") -> torch.Tensor:
    """Standard sigmoid focal loss (Lin et al. 2017): ``-alpha_t (1 - p_t)^gamma log p_t``.

    The same values as ``torchvision.ops.sigmoid_focal_loss`` (``alpha_t = alpha`` for
    foreground, ``1 - alpha`` for background; ``alpha=None`` or negative: no class weight), with
    ``(1 - p_t)^gamma`` computed as ``exp(gamma * logsigmoid(-z_t))``. Defaults are PointRCNN's
    (``alpha = 0.25``, ``gamma = 2``). Shapes as :func:`distance_focal_loss`.
    """
    if gamma < 0:
        raise ValueError(f"gamma must be >= 0, got {gamma}")
    log_pt, log_1m_pt = _log_pt(logits, targets)
    loss = -torch.exp(gamma * log_1m_pt) * log_pt
    return _reduce(loss * _alpha_t(alpha, targets, logits), reduction)


class DistanceFactor(nn.Module):
    """The DSE distance branch: ``(|x|, |y|) -> FC -> ReLU -> FC -> softmax over bins -> d``.

    Bin ``k`` of ``bins`` has the value ``v_k = d_min + (1 - d_min) k / (bins - 1)``; ``d`` is
    ``sum_k softmax_k v_k``, so ``d in [d_min, 1] ⊂ [0, 1]``. The inputs are divided by
    ``max_range`` (metres) so that the first layer sees values of order 1. ``plane_axes`` names
    the two ground-plane coordinates: ``(0, 1)`` (x, y) in the LiDAR frame, ``(0, 2)`` (x, z) for
    points in KITTI's rectified camera frame (PointRCNN's convention).

    The training target with ``distance_target="range"`` (:func:`dse_loss`; :meth:`target`) is the
    value of the point's planar range
    ``r = sqrt(x^2 + y^2)``: ``tau = d_min + (1 - d_min) min(r / max_range, 1)``, as a two-hot
    distribution over the two bins around ``tau`` whose expectation is ``tau``; :meth:`loss` is the
    cross-entropy to it.

    Shapes: xyz ``[..., 3+]`` -> ``(d [...], bin logits [..., bins])``.
    """

    def __init__(self, hidden: int = 32, bins: int = 8, d_min: float = 0.25, max_range: float = 70.0,
                 plane_axes: tuple[int, int] = (0, 1)):
        super().__init__()
        plane_axes = tuple(int(a) for a in plane_axes)
        if len(plane_axes) != 2 or len(set(plane_axes)) != 2 or not set(plane_axes) <= {0, 1, 2}:
            raise ValueError(f"plane_axes must be two different axes of 0, 1, 2, got {plane_axes}")
        self.plane_axes = plane_axes
        if bins < 2:
            raise ValueError(f"the distance branch needs at least 2 bins, got {bins}")
        if not 0 <= d_min < 1:
            raise ValueError(f"d_min must be in [0, 1), got {d_min}")
        if max_range <= 0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        self.fc1, self.fc2 = nn.Linear(2, hidden), nn.Linear(hidden, bins)
        self.bins, self.d_min, self.max_range = bins, d_min, max_range
        self.register_buffer("values", torch.linspace(d_min, 1.0, bins), persistent=False)

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self._plane(xyz).abs() / self.max_range
        logits = self.fc2(torch.relu(self.fc1(x)))
        d = (logits.softmax(-1) * self.values.to(logits.dtype)).sum(-1)
        return d, logits

    def _plane(self, xyz: torch.Tensor) -> torch.Tensor:
        return xyz[..., self.plane_axes]

    def target_value(self, xyz: torch.Tensor) -> torch.Tensor:
        """The distance factor a point at ``xyz [..., 3+]`` should get: ``[...]`` in ``[d_min, 1]``."""
        r = self._plane(xyz).detach().norm(dim=-1)
        return self.d_min + (1 - self.d_min) * (r / self.max_range).clamp(max=1.0)

    def target(self, xyz: torch.Tensor) -> torch.Tensor:
        """Two-hot bin distribution ``[..., bins]`` whose expectation is :meth:`target_value`."""
        u = (self.target_value(xyz) - self.d_min) / (1 - self.d_min) * (self.bins - 1)
        lo = u.floor().clamp(0, self.bins - 2)
        hi_w = (u - lo).clamp(0, 1)
        out = xyz.new_zeros(*u.shape, self.bins)
        out.scatter_(-1, lo.long().unsqueeze(-1), (1 - hi_w).unsqueeze(-1))
        out.scatter_add_(-1, lo.long().unsqueeze(-1) + 1, hi_w.unsqueeze(-1))
        return out

    @staticmethod
    def loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy of bin logits ``[..., bins]`` to a target distribution ``[..., bins]``."""
        return -(target * logits.log_softmax(-1)).sum(-1).mean()


@dataclass
class DSEOutput:
    """What :class:`DSE` returns (all ``[B, N, ...]`` row-aligned with the input points).

    ``features``: semantic features ``f^s [B, N, C_s]``; ``logits`` / ``prob``: foreground logit and
    probability ``[B, N]``; ``distance_factor``: ``d [B, N]`` in ``[0, 1]`` (None without the distance
    branch); ``distance_logits``: bin logits ``[B, N, bins]``; ``distance_target``: two-hot training
    target ``[B, N, bins]`` (no gradient).
    """

    features: torch.Tensor
    logits: torch.Tensor
    prob: torch.Tensor
    distance_factor: torch.Tensor | None = None
    distance_logits: torch.Tensor | None = None
    distance_target: torch.Tensor | None = None

    def __getitem__(self, key: str):
        return getattr(self, key)


class DSE(nn.Module):
    """Distance-aware Semantic Enhancement: per-point foreground segmentation whose hidden
    features are the semantic features ``f^s``, and a distance factor ``d`` for eq. 8.

    Segmentation branch: ``in_dim -> dims[0] -> dims[1] -> dims[2]`` (linear + BN + ReLU each),
    then a linear to one logit (four FC layers), sigmoid. ``f^s`` is the output of the third
    layer (``C_s = dims[-1]``). The last layer's bias starts at ``-log((1 - prior) / prior)``, the
    focal-loss initialisation that keeps the first steps from being swamped by background.

    Args:
        in_dim: channels of ``f^g``.
        dims: widths of the three hidden layers.
        distance: build the distance branch (``False`` for the "DSE without d" ablation).
        distance_hidden, bins, d_min, max_range, plane_axes: see :class:`DistanceFactor`.
        prior: initial foreground probability.

    Shapes: features ``[B, N, in_dim]``, xyz ``[B, N, 3+]`` -> :class:`DSEOutput`.
    """

    def __init__(self, in_dim: int, dims: tuple[int, int, int] = (64, 64, 32), distance: bool = True,
                 distance_hidden: int = 32, bins: int = 8, d_min: float = 0.25, max_range: float = 70.0,
                 plane_axes: tuple[int, int] = (0, 1), prior: float = 0.01):
        super().__init__()
        dims = tuple(dims)
        if len(dims) != 3:
            raise ValueError(f"DSE has four FC layers: give the three hidden widths, got dims={list(dims)}")
        if not 0 < prior < 1:
            raise ValueError(f"prior must be in (0, 1), got {prior}")
        self.hidden = nn.Sequential(LinearBN(in_dim, dims[0], bias=True), LinearBN(dims[0], dims[1], bias=True),
                                    LinearBN(dims[1], dims[2], bias=True))
        self.classifier = nn.Linear(dims[2], 1)
        nn.init.constant_(self.classifier.bias, -float(torch.log(torch.tensor((1 - prior) / prior))))
        self.distance = DistanceFactor(distance_hidden, bins, d_min, max_range, plane_axes) if distance else None
        self.in_dim, self.out_channels = in_dim, dims[2]

    def forward(self, features: torch.Tensor, xyz: torch.Tensor) -> DSEOutput:
        if features.dim() != 3 or features.shape[-1] != self.in_dim:
            raise ValueError(f"DSE expects features [B, N, {self.in_dim}], got {list(features.shape)}")
        if xyz.shape[:2] != features.shape[:2] or xyz.shape[-1] < 3:
            raise ValueError(f"xyz {list(xyz.shape)} must be [B, N, 3+] row-aligned with features "
                             f"{list(features.shape)}")
        sem = self.hidden(features)
        logits = self.classifier(sem).squeeze(-1)
        out = DSEOutput(features=sem, logits=logits, prob=torch.sigmoid(logits))
        if self.distance is not None:
            out.distance_factor, out.distance_logits = self.distance(xyz)
            out.distance_target = self.distance.target(xyz)
        return out


def normalised_distance(d: torch.Tensor, mean: float, valid: torch.Tensor | None = None,
                        eps: float = D_EPS) -> torch.Tensor:
    """The distance factor rescaled to a fixed mean: ``d~_i = mean * d_i / <d>``.

    ``<d>`` is the mean of ``d`` over the points where ``valid`` holds (all points when ``valid``
    is None or holds nowhere), **not** detached, so ``d~`` is invariant to a common scale of ``d``
    (homogeneous of degree 0) and ``<d~>`` over the valid points is exactly ``mean``. With
    ``d in [d_min, 1]`` and ``mean <= d_min``, ``d~ in [mean * d_min, 1]``.

    Why it keeps a ``d`` trained through eq. 8 from collapsing: for any loss ``L(d~)``, by the
    chain rule with ``g_i = dL/dd~_i``,

        dL/dd_k = (mean / <d>) (g_k - gbar),   gbar = sum_i g_i d_i / sum_i d_i,

    so ``sum_k d_k dL/dd_k = 0``: no gradient along ``d -> c d`` (the collapse direction, which
    for eq. 8 is always downhill, ``dL/dd > 0``). What is left moves ``d`` between points, down
    where a point's marginal loss ``g_k`` is above the ``d``-weighted mean ``gbar``, up below it.

    Shapes: ``d [...]``, ``valid [...]`` (bool) -> ``[...]``.
    """
    if mean <= 0:
        raise ValueError(f"the mean of the normalised distance factor must be positive, got {mean}")
    if valid is not None and valid.any():
        w = valid.to(d.dtype)
        avg = (d * w).sum() / w.sum()
    else:
        avg = d.mean()
    return mean * d / avg.clamp_min(eps)


def dse_loss(out: DSEOutput, labels: torch.Tensor, use_distance: bool = True, alpha: float | None = 0.25,
             gamma: float = 2.0, distance_alpha: float | None = None, normalise: str = "positive",
             distance_weight: float = 1.0, distance_target: str = "range",
             distance_mean: float | None = None) -> dict[str, torch.Tensor]:
    """Training loss of a :class:`DSE` output against per-point foreground labels.

    Segmentation term: eq. 8 with the distance factor when ``use_distance`` (class weight
    ``distance_alpha``, none by default), else the standard focal loss (``alpha``, ``gamma``).
    Points labelled ``< 0`` are ignored (e.g. PointRCNN's margin around each box).
    ``normalise="positive"`` divides the summed loss by the number of foreground points (at least
    1; PointRCNN), ``"mean"`` by the number of labelled points.

    How the distance factor enters (with ``use_distance``), ``distance_target``:

    - ``"range"``: eq. 8 with ``d`` detached; distance term ``distance_weight`` times the
      cross-entropy of the distance bins to their range target (mean over all points);
    - ``"learned"``: eq. 8 with ``d~ = distance_mean * d / <d>`` (:func:`normalised_distance`,
      ``<d>`` over the labelled points), **not** detached, so eq. 8's gradient alone trains the
      distance branch; no distance term (``distance_loss`` is 0). Per point, with
      ``a = -log p_t``, ``b = -log(1 - p_t)``, eq. 8 is ``L(d) = a d exp(-b / d)``:

          dL/dd = a exp(-b/d) (1 + b/d) > 0,   d2L/dd2 = a b^2 exp(-b/d) / d^3 > 0,

      so a raw ``d`` only shrinks (to its floor); the normalisation removes that direction
      (``sum_k d_k dL/dd_k = 0``). Under the fixed mean the loss is strictly convex in ``d~`` and
      its minimum has ``dL_i/dd~_i`` equal for all points; since ``dL/dd -> 0`` as ``d -> 0``, no
      point's ``d~`` goes to 0 there, and easy points (small ``a``) get the larger ``d~``.
      ``distance_mean`` is required; ``distance_mean <= d_min`` keeps ``d~ <= 1``.

    Shapes: labels ``[B, N]`` (int, bool or float) -> dict of scalars ``loss`` (the total),
    ``seg_loss``, ``distance_loss``.
    """
    logits = out.logits
    if labels.shape != logits.shape:
        raise ValueError(f"labels {list(labels.shape)} must be [B, N] like the logits {list(logits.shape)}")
    if normalise not in NORMALISATIONS:
        raise ValueError(f"unknown normalisation {normalise!r}; choose one of {NORMALISATIONS}")
    if distance_target not in DISTANCE_TARGETS:
        raise ValueError(f"unknown distance_target {distance_target!r}; choose one of {DISTANCE_TARGETS}")
    labels = labels.to(logits.dtype)
    valid = labels >= 0
    target = labels.clamp(min=0)
    if use_distance:
        if out.distance_factor is None:
            raise ValueError("this DSE has no distance branch: build it with distance=True "
                             "or train with use_distance=False")
        if distance_target == "learned":
            if distance_mean is None:
                raise ValueError("distance_target='learned' needs distance_mean, the mean of the "
                                 "normalised distance factor (e.g. the branch's d_min)")
            d = normalised_distance(out.distance_factor, distance_mean, valid)
            per_point = distance_focal_loss(logits, target, d, distance_alpha, reduction="none")
            dist = logits.new_zeros(())
        else:
            per_point = distance_focal_loss(logits, target, out.distance_factor.detach(), distance_alpha,
                                            reduction="none")
            dist = distance_weight * DistanceFactor.loss(out.distance_logits, out.distance_target)
    else:
        per_point = focal_loss(logits, target, gamma, alpha, reduction="none")
        dist = logits.new_zeros(())
    per_point = per_point * valid
    denom = (target * valid).sum() if normalise == "positive" else valid.sum().to(logits.dtype)
    seg = per_point.sum() / denom.clamp(min=1)
    return {"loss": seg + dist, "seg_loss": seg, "distance_loss": dist}
