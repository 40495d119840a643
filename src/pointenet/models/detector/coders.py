"""Box coders of the detector: how a box is written as network outputs, and the loss on them.

- :class:`ResidualCoder`: residuals against a reference box (centre offsets over the reference's
  BEV diagonal, log sizes, a yaw difference or a sin / cos pair); stage 2 codes a box against its
  proposal with it.
- :class:`BinBasedCoder`: PointRCNN's bin-based code of a box from one of its points (BEV offsets
  as a bin and a residual, heading bins, size residuals over a mean size) with its regression loss;
  stage 1 proposes boxes with it.

Boxes follow the conventions of :mod:`pointenet.ops.boxes`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ...ops._checks import check_boxes
from ...ops.angles import limit_period

#: Size floor applied before taking logarithms in :class:`ResidualCoder`.
_MIN_SIZE = 1e-5


class ResidualCoder:
    """Residual encoding of boxes relative to reference (anchor) boxes.

    With reference ``(xa, ya, za, la, wa, ha, ra)`` and ``d = sqrt(la^2 + wa^2)`` the code is
    ``((x - xa)/d, (y - ya)/d, (z - za)/ha, log(l/la), log(w/wa), log(h/ha), yaw code)`` where the
    yaw code is the plain difference ``yaw - ra`` (``code_size`` 7, default) or, with
    ``encode_angle_by_sincos``, the pair ``(cos yaw - cos ra, sin yaw - sin ra)`` (``code_size``
    8; decoding then returns yaw in ``(-pi, pi]``). Box sizes are floored at 1e-5 before the log.

    With ``symmetric_heading`` the yaw is coded modulo ``pi`` (a box and its half turn are the same
    box; a symmetric object gives no cue to tell them apart, and regressing both directions of one
    axis averages them into no direction): the sin / cos pair is that of twice the yaw,
    ``(cos 2yaw - cos 2ra, sin 2yaw - sin 2ra)``, and the plain difference is folded into
    ``[-pi/2, pi/2)``; decoding returns a yaw within ``pi/2`` of the reference's.

    For point-based detectors, :meth:`anchors_from_points` builds reference boxes from points and a
    mean size.
    """

    def __init__(self, encode_angle_by_sincos: bool = False, symmetric_heading: bool = False):
        self.encode_angle_by_sincos = encode_angle_by_sincos
        self.symmetric_heading = symmetric_heading

    @property
    def code_size(self) -> int:
        return 8 if self.encode_angle_by_sincos else 7

    @staticmethod
    def anchors_from_points(points: torch.Tensor, mean_size: torch.Tensor) -> torch.Tensor:
        """Reference boxes centred on points: ``points [N, 3+]``, ``mean_size [N, 3] | [3]`` ->
        ``[N, 7]`` with yaw 0."""
        size = torch.as_tensor(mean_size, dtype=points.dtype, device=points.device)
        size = size.expand(points.shape[0], 3)
        return torch.cat([points[:, :3], size, points.new_zeros(points.shape[0], 1)], 1)

    @staticmethod
    def _check_anchors(anchors: torch.Tensor) -> None:
        check_boxes(anchors, "anchors", (7,))
        if (anchors[..., 3:6] <= 0).any():
            raise ValueError("anchors must have positive sizes")

    def encode(self, boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """Encode boxes against references.

        Args:
            boxes: ``[..., 7]`` float target boxes.
            anchors: ``[..., 7]`` reference boxes, broadcastable to ``boxes``.

        Returns:
            ``[..., code_size]`` codes.
        """
        check_boxes(boxes, "boxes", (7,))
        self._check_anchors(anchors)
        xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
        x, y, z, l, w, h, r = boxes.unbind(-1)
        diag = torch.sqrt(la ** 2 + wa ** 2)
        size = torch.stack([l, w, h], -1).clamp_min(_MIN_SIZE)
        codes = [(x - xa) / diag, (y - ya) / diag, (z - za) / ha,
                 *torch.log(size / torch.stack([la, wa, ha], -1)).unbind(-1)]
        if self.encode_angle_by_sincos:
            f = 2.0 if self.symmetric_heading else 1.0
            codes += [torch.cos(f * r) - torch.cos(f * ra), torch.sin(f * r) - torch.sin(f * ra)]
        elif self.symmetric_heading:
            codes.append(limit_period(r - ra, 0.5, math.pi))
        else:
            codes.append(r - ra)
        return torch.stack(torch.broadcast_tensors(*codes), -1)

    def decode(self, codes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """Invert :meth:`encode`.

        Args:
            codes: ``[..., code_size]`` float codes.
            anchors: ``[..., 7]`` reference boxes, broadcastable.

        Returns:
            ``[..., 7]`` boxes.
        """
        if codes.shape[-1] != self.code_size:
            raise ValueError(f"codes must have {self.code_size} columns, got {list(codes.shape)}")
        self._check_anchors(anchors)
        xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
        diag = torch.sqrt(la ** 2 + wa ** 2)
        xt, yt, zt, lt, wt, ht = codes[..., :6].unbind(-1)
        if self.encode_angle_by_sincos:
            f = 2.0 if self.symmetric_heading else 1.0
            r = torch.atan2(codes[..., 7] + torch.sin(f * ra), codes[..., 6] + torch.cos(f * ra)) / f
            if self.symmetric_heading:  # 2 yaw is known modulo 2 pi: the yaw nearest the reference's
                r = ra + limit_period(r - ra, 0.5, math.pi)
        else:
            r = codes[..., 6] + ra
        parts = [xt * diag + xa, yt * diag + ya, zt * ha + za,
                 torch.exp(lt) * la, torch.exp(wt) * wa, torch.exp(ht) * ha, r]
        return torch.stack(torch.broadcast_tensors(*parts), -1)


class BinBasedCoder:
    """PointRCNN's bin-based box encoding of proposals from foreground points.

    Per point, the BEV offsets (LiDAR x and y) from the point to the box centre are shifted into
    ``[0, 2 * loc_scope]``, classified into ``K = 2 * loc_scope / loc_bin_size`` bins and refined by
    a residual normalised by the bin size (in ``[-0.5, 0.5]``); offsets beyond the scope are
    clamped to it. The vertical offset ``z_box - z_point`` is regressed directly (metres). Yaw,
    taken modulo ``2*pi``, is classified into ``H = num_heading_bin`` bins centred on
    ``k * 2*pi/H`` with a residual normalised by half a bin (in ``[-1, 1]``). Sizes are residuals
    relative to a mean size: ``(lwh - mean) / mean``.

    Prediction layout (``code_size = 4K + 1 + 2H + 3`` columns)::

        [0, K)            x-bin logits
        [K, 2K)           y-bin logits
        [2K, 3K)          x residuals, one per x bin (the one at the chosen bin is used)
        [3K, 4K)          y residuals, one per y bin
        [4K]              z offset
        [4K+1, 4K+1+H)    heading-bin logits
        [4K+1+H, 4K+1+2H) heading residuals, one per heading bin
        [4K+1+2H, +3)     size residuals (l, w, h)
    """

    def __init__(self, loc_scope: float = 3.0, loc_bin_size: float = 0.5, num_heading_bin: int = 12):
        bins = 2 * loc_scope / loc_bin_size
        if loc_scope <= 0 or loc_bin_size <= 0 or abs(bins - round(bins)) > 1e-6:
            raise ValueError(f"2 * loc_scope ({loc_scope}) must be a positive multiple of "
                             f"loc_bin_size ({loc_bin_size})")
        if num_heading_bin < 1:
            raise ValueError(f"num_heading_bin must be >= 1, got {num_heading_bin}")
        self.loc_scope = float(loc_scope)
        self.loc_bin_size = float(loc_bin_size)
        self.num_loc_bin = int(round(bins))
        self.num_heading_bin = int(num_heading_bin)

    @property
    def code_size(self) -> int:
        return 4 * self.num_loc_bin + 1 + 2 * self.num_heading_bin + 3

    def _slices(self) -> dict[str, slice]:
        K, H = self.num_loc_bin, self.num_heading_bin
        o = 4 * K + 1
        return {"x_bin": slice(0, K), "y_bin": slice(K, 2 * K), "x_res": slice(2 * K, 3 * K),
                "y_res": slice(3 * K, 4 * K), "z_res": slice(4 * K, o), "heading_bin": slice(o, o + H),
                "heading_res": slice(o + H, o + 2 * H), "size_res": slice(o + 2 * H, o + 2 * H + 3)}

    @property
    def _angle_per_bin(self) -> float:
        return 2 * math.pi / self.num_heading_bin

    @staticmethod
    def _mean(mean_size, points: torch.Tensor) -> torch.Tensor:
        mean = torch.as_tensor(mean_size, dtype=points.dtype, device=points.device)
        if mean.shape not in ((3,), (points.shape[0], 3)):
            raise ValueError(f"mean_size must have shape [3] or [{points.shape[0]}, 3], "
                             f"got {list(mean.shape)}")
        if (mean <= 0).any():
            raise ValueError("mean_size must be positive")
        return mean.expand(points.shape[0], 3)

    def encode(self, points: torch.Tensor, boxes: torch.Tensor, mean_size) -> dict[str, torch.Tensor]:
        """Training targets for each (point, box) pair.

        Args:
            points: ``[N, 3+]`` float points.
            boxes: ``[N, 7]`` float boxes, the box each point belongs to.
            mean_size: ``[3]`` or ``[N, 3]`` mean (l, w, h) of the class.

        Returns:
            dict with int64 ``x_bin``, ``y_bin``, ``heading_bin`` ``[N]`` and float ``x_res``,
            ``y_res`` (in bin sizes), ``z_res`` (metres), ``heading_res`` (in half bins) ``[N]``
            and ``size_res`` ``[N, 3]``.
        """
        check_boxes(boxes, "boxes", (7,), ndim=2)
        if points.dim() != 2 or points.shape[1] < 3 or points.shape[0] != boxes.shape[0]:
            raise ValueError(f"points must be [{boxes.shape[0]}, 3+], got {list(points.shape)}")
        mean = self._mean(mean_size, points)
        K, size = self.num_loc_bin, self.loc_bin_size
        shift = (boxes[:, :2] - points[:, :2] + self.loc_scope).clamp(0.0, 2 * self.loc_scope)
        loc_bin = torch.floor(shift / size).long().clamp_(0, K - 1)
        loc_res = shift / size - (loc_bin.to(shift.dtype) + 0.5)
        apb = self._angle_per_bin
        yaw = torch.remainder(torch.remainder(boxes[:, 6], 2 * math.pi) + apb / 2, 2 * math.pi)
        h_bin = torch.floor(yaw / apb).long().clamp_(0, self.num_heading_bin - 1)
        h_res = (yaw - (h_bin.to(yaw.dtype) + 0.5) * apb) / (apb / 2)
        return {"x_bin": loc_bin[:, 0], "y_bin": loc_bin[:, 1], "x_res": loc_res[:, 0],
                "y_res": loc_res[:, 1], "z_res": boxes[:, 2] - points[:, 2],
                "heading_bin": h_bin, "heading_res": h_res, "size_res": (boxes[:, 3:6] - mean) / mean}

    def _check_pred(self, pred: torch.Tensor) -> None:
        if pred.dim() != 2 or pred.shape[1] != self.code_size:
            raise ValueError(f"prediction must be [N, {self.code_size}], got {list(pred.shape)}")

    def decode(self, points: torch.Tensor, pred: torch.Tensor, mean_size) -> torch.Tensor:
        """Boxes from predictions (arg-max bins plus the residual at that bin).

        Args:
            points: ``[N, 3+]`` float points.
            pred: ``[N, code_size]`` predictions in the documented layout.
            mean_size: ``[3]`` or ``[N, 3]``.

        Returns:
            ``[N, 7]`` boxes, yaw in ``[-pi, pi)``.
        """
        self._check_pred(pred)
        sl = self._slices()
        mean = self._mean(mean_size, points)

        def pick(bin_key: str, res_key: str) -> tuple[torch.Tensor, torch.Tensor]:
            idx = pred[:, sl[bin_key]].argmax(1, keepdim=True)
            return idx.squeeze(1).to(pred.dtype), pred[:, sl[res_key]].gather(1, idx).squeeze(1)

        size = self.loc_bin_size
        xb, xr = pick("x_bin", "x_res")
        yb, yr = pick("y_bin", "y_res")
        x = points[:, 0] + (xb + 0.5 + xr) * size - self.loc_scope
        y = points[:, 1] + (yb + 0.5 + yr) * size - self.loc_scope
        z = points[:, 2] + pred[:, sl["z_res"]].squeeze(1)
        hb, hr = pick("heading_bin", "heading_res")
        yaw = limit_period((hb + hr / 2) * self._angle_per_bin)
        lwh = mean * (1 + pred[:, sl["size_res"]])
        return torch.cat([torch.stack([x, y, z], 1), lwh, yaw.unsqueeze(1)], 1)

    def loss(self, pred: torch.Tensor, targets: dict[str, torch.Tensor], weights: torch.Tensor | None = None,
             size_weight: float = 3.0, beta: float = 1.0) -> dict[str, torch.Tensor]:
        """PointRCNN's bin-based regression loss.

        Cross-entropy for the x, y and heading bins; smooth-L1 (``beta``) for the residuals at the
        target bins, the z offset and the size residuals. Each term is a weighted mean over points.

        Args:
            pred: ``[N, code_size]`` predictions.
            targets: the dict returned by :meth:`encode`.
            weights: optional ``[N]`` per-point weights (e.g. a foreground mask); default all 1.
            size_weight: weight of the size term in the total (3, as PointRCNN's RPN).

        Returns:
            dict of scalar terms ``loc`` (x/y bins, x/y residuals, z), ``angle`` (heading bin and
            residual), ``size``, and ``loss = loc + angle + size_weight * size``.
        """
        self._check_pred(pred)
        sl = self._slices()
        w = pred.new_ones(pred.shape[0]) if weights is None else weights.to(pred.dtype)
        norm = w.sum().clamp_min(torch.finfo(pred.dtype).eps)

        def mean(per_point: torch.Tensor) -> torch.Tensor:
            return (per_point * w).sum() / norm

        def ce(key: str) -> torch.Tensor:
            return mean(F.cross_entropy(pred[:, sl[key]], targets[key], reduction="none"))

        def at_bin(bin_key: str, res_key: str) -> torch.Tensor:
            got = pred[:, sl[res_key]].gather(1, targets[bin_key].unsqueeze(1)).squeeze(1)
            return mean(F.smooth_l1_loss(got, targets[res_key].to(pred.dtype), reduction="none", beta=beta))

        z = F.smooth_l1_loss(pred[:, sl["z_res"]].squeeze(1), targets["z_res"].to(pred.dtype),
                             reduction="none", beta=beta)
        size = F.smooth_l1_loss(pred[:, sl["size_res"]], targets["size_res"].to(pred.dtype),
                                reduction="none", beta=beta).sum(1)
        loc = ce("x_bin") + ce("y_bin") + at_bin("x_bin", "x_res") + at_bin("y_bin", "y_res") + mean(z)
        angle = ce("heading_bin") + at_bin("heading_bin", "heading_res")
        size = mean(size)
        return {"loc": loc, "angle": angle, "size": size, "loss": loc + angle + size_weight * size}
