"""Scene level: PointeNet as a plug-in of a point-based 3D detector (§3.5, Tab. 4 and 6).

- :class:`SceneMGE`: the MGE encoder (:class:`~pointenet.nn.MGE`, the same stages as the
  object-level networks) over a LiDAR frame, then feature propagation back up to every input
  point: per-point geometric features ``f^g``.
- :class:`PointeNetPlugin`: ``SceneMGE`` plus the optional DSE; its ``features``
  (``concat(f^g, f^s)``) are concatenated by the detector to its own backbone point features.

Sizes (``SCENE_SIZES``): ``kitti`` for 16,384-point KITTI frames (the paper's setting, about
1.4 M parameters with DSE), ``slim`` for 4,096-point frames on a CPU.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from ..nn import MGE
from ..nn.dse import DISTANCE_TARGETS, DSE, dse_loss
from ..ops._checks import check_points
from .pointenet import Decoder
from .registry import register_model

#: Keyword arguments of :class:`SceneMGE` and :class:`~pointenet.nn.dse.DSE` per size. Encoder
#: levels (16,384 input points): 16,384 -> 4,096 -> 1,024 -> 256 -> 64; neighbourhoods of 16
#: points (PointRCNN's smaller scale), normals / curvature on the two finest stages as in the
#: object-level presets.
SCENE_SIZES: dict[str, dict[str, dict]] = {
    "kitti": {
        "mge": dict(num_points=16384, embed_dim=30, k=16, reducers=(4, 4, 4, 4),
                    dim_expansion=(2, 2, 2, 2), blocks=(1, 1, 1, 1), surface_neighbours=(16, 16, None, None),
                    decoder_dims=(320, 256, 128, 64), decoder_blocks=(1, 1, 1, 1)),
        "dse": dict(dims=(128, 128, 64)),
    },
    "slim": {
        "mge": dict(num_points=4096, embed_dim=12, k=16, reducers=(4, 4, 4, 4),
                    dim_expansion=(2, 2, 2, 1), blocks=(1, 1, 1, 1), surface_neighbours=(16, 16, None, None),
                    decoder_dims=(64, 64, 32, 32), decoder_blocks=(0, 0, 0, 1)),
        "dse": dict(dims=(32, 32, 16)),
    },
}

MODES = ("mge", "mge_dse", "mge_dse_nod")
#: Floor ``d_min`` of the distance bins (and mean of the normalised ``d``) with
#: ``distance_target="learned"`` unless the ``dse`` overrides give one: mean ``d = 1/2``, the focal
#: loss's ``gamma = 2`` on average, and ``d in [1/4, 1]``, the range of the range-fitted ``d``.
LEARNED_D_MIN = 0.5


class SceneMGE(nn.Module):
    """Scene-level Multivariate Geometric Encoding: per-point geometric features of a LiDAR frame.

    Encoder: :class:`~pointenet.nn.MGE` (raw-point embedding, then FPS -> kNN -> MLGA stages with
    the spatial, normal and curvature branches). Decoder: :class:`~pointenet.models.pointenet.Decoder`,
    one :class:`~pointenet.models.pointenet.FeaturePropagation` per stage, from the coarsest level back
    to the input points (3-NN inverse-distance interpolation, concatenation with the encoder's
    skip features, linear + BN + ReLU, ``decoder_blocks`` residual blocks).

    Input ``points [B, N, 3 | 4]``: xyz in metres (LiDAR frame), then optionally the reflectance.
    With ``in_channels=4`` the reflectance is an input feature; with ``in_channels=3`` a 4th
    column is ignored. Output ``f^g [B, N, out_channels]``, row ``i`` belonging to input point ``i``.
    ``N`` may differ from ``num_points`` (which only records the intended frame size) as long as
    it is at least :meth:`min_points`. Memory is bounded: kNN and interpolation work in blocks of
    at most 64 Mi distances, and MLGA evaluates neighbourhoods in chunks without gradients.
    """

    def __init__(self, in_channels: int = 4, num_points: int = 16384, embed_dim: int = 30, k: int = 16,
                 reducers: tuple[int, ...] = (4, 4, 4, 4), dim_expansion: tuple[int, ...] = (2, 2, 2, 2),
                 blocks: tuple[int, ...] = (1, 1, 1, 1),
                 surface_neighbours: tuple[int | None, ...] = (16, 16, None, None),
                 decoder_dims: tuple[int, ...] = (320, 256, 128, 64),
                 decoder_blocks: tuple[int, ...] = (1, 1, 1, 1), **stage_kwargs):
        super().__init__()
        if in_channels not in (3, 4):
            raise ValueError(f"in_channels must be 3 (xyz) or 4 (xyz + reflectance), got {in_channels}")
        self.in_channels, self.num_points = in_channels, num_points
        self.encoder = MGE(in_channels, embed_dim, k, list(reducers), list(dim_expansion), list(blocks),
                           list(surface_neighbours), **stage_kwargs)
        bad = [st.cfg.out_dim for st in self.encoder.stages if st.cfg.out_dim % 6
               and (st.spatial.use_pose or (len(st.embed) and st.cfg.surface_embedding == "pose"))]
        if bad:
            raise ValueError(f"stage widths {bad} (embed_dim x dim_expansion) must be multiples of 6 for the "
                             f"PosE of xyz offsets; e.g. embed_dim 12, 18, 24 or 30 with expansion 2")
        self.decoder = Decoder(self.encoder.dims, decoder_dims, decoder_blocks)
        self.out_channels = self.decoder.out_dim

    def min_points(self) -> int:
        """Fewest points per frame the encoder can group."""
        return self.encoder.min_points()

    def _check(self, points: torch.Tensor) -> None:
        check_points(points, "points", 3, at_least=True)
        if points.shape[-1] < self.in_channels:
            raise ValueError(f"this SceneMGE takes xyz + reflectance: points must be [B, N, 4], "
                             f"got {list(points.shape)}")
        if points.shape[1] < self.min_points():
            raise ValueError(f"too few points: the scene encoder needs at least {self.min_points()} "
                             f"per frame, got {points.shape[1]}")

    def encode(self, points: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The encoder levels ``[(xyz_i [B, N_i, 3], feat_i [B, N_i, dims[i]])]``, finest first."""
        self._check(points)
        return self.encoder(points[..., :3].contiguous(), points[..., : self.in_channels])

    def decode(self, levels: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """Feature propagation from the coarsest level to level 0: ``[B, N_0, out_channels]``."""
        return self.decoder(levels)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(points))


def _size(size: str) -> dict[str, dict]:
    if size not in SCENE_SIZES:
        raise ValueError(f"unknown plug-in size {size!r}; choose one of {sorted(SCENE_SIZES)}")
    return copy.deepcopy(SCENE_SIZES[size])


@register_model("pointenet-plugin")
class PointeNetPlugin(nn.Module):
    """PointeNet as a detector plug-in: ``SceneMGE`` (+ DSE), eq. 1 ``f = C(f^g, Phi_sem(f^g))``.

    Modes (the rows of the paper's DSE ablation):

    - ``"mge"``: geometric features only; no auxiliary loss;
    - ``"mge_dse"``: DSE with the distance factor, trained with eq. 8 (plus the distance-branch
      cross-entropy to the range map, ``distance_target="range"``; or, with
      ``distance_target="learned"``, eq. 8 alone trains the distance branch through the
      normalised ``d~ = d_min * d / <d>``, see :func:`~pointenet.nn.dse.dse_loss`);
    - ``"mge_dse_nod"``: DSE without the distance branch, trained with the standard focal loss
      (``alpha=0.25``, ``gamma=2``, PointRCNN's).

    Args:
        mode: one of ``MODES``.
        size: ``"kitti"`` or ``"slim"`` (``SCENE_SIZES``).
        in_channels: 3 (xyz) or 4 (xyz + reflectance).
        mge, dse: keyword overrides of :class:`SceneMGE` / :class:`~pointenet.nn.dse.DSE` for this size.
        alpha, gamma: focal-loss settings of ``mge_dse_nod``; distance_alpha: optional class
            weight in eq. 8 (None: as written); normalise, distance_weight: see
            :func:`~pointenet.nn.dse.dse_loss`.
        distance_target: how ``mge_dse`` trains ``d``: ``"range"`` (fitted to the range map,
            detached in eq. 8) or ``"learned"`` (through eq. 8, normalised to the mean ``d_min``
            of the distance bins, which then default to :data:`LEARNED_D_MIN`).

    ``forward(points [B, N, 3|4])`` returns a dict: ``features [B, N, out_channels]``
    (``concat(f^g, f^s)``; ``f^g`` alone in ``mge`` mode), ``seg_logits [B, N]``,
    ``distance_factor [B, N]`` (None where the mode has none), and ``geometric``, ``dse`` (the
    :class:`~pointenet.nn.dse.DSEOutput` or None). ``loss(out, fg_labels [B, N])`` returns the
    scalar auxiliary loss (labels 1 foreground, 0 background, < 0 ignored).
    """

    def __init__(self, mode: str = "mge_dse", size: str = "kitti", in_channels: int = 4,
                 mge: dict | None = None, dse: dict | None = None, alpha: float | None = 0.25,
                 gamma: float = 2.0, distance_alpha: float | None = None, normalise: str = "positive",
                 distance_weight: float = 1.0, distance_target: str = "range"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown plug-in mode {mode!r}; choose one of {MODES}")
        if distance_target not in DISTANCE_TARGETS:
            raise ValueError(f"unknown distance_target {distance_target!r}; choose one of {DISTANCE_TARGETS}")
        if distance_target == "learned" and mode != "mge_dse":
            raise ValueError(f"distance_target='learned' trains the distance factor: it needs mode 'mge_dse', "
                             f"got {mode!r}")
        cfg = _size(size)
        cfg["mge"].update(mge or {})
        if distance_target == "learned":
            cfg["dse"]["d_min"] = LEARNED_D_MIN
        cfg["dse"].update(dse or {})
        self.mode, self.size, self.distance_target = mode, size, distance_target
        self.mge = SceneMGE(in_channels=in_channels, **cfg["mge"])
        self.dse = None
        if mode != "mge":
            cfg["dse"]["distance"] = mode == "mge_dse"
            self.dse = DSE(self.mge.out_channels, **cfg["dse"])
        self.out_channels = self.mge.out_channels + (self.dse.out_channels if self.dse is not None else 0)
        self.loss_kwargs = dict(alpha=alpha, gamma=gamma, distance_alpha=distance_alpha, normalise=normalise,
                                distance_weight=distance_weight)
        if distance_target == "learned":
            if self.dse.distance.d_min <= 0:
                raise ValueError("distance_target='learned' normalises d to the mean d_min: d_min must be "
                                 f"positive, got {self.dse.distance.d_min}")
            self.loss_kwargs.update(distance_target="learned", distance_mean=self.dse.distance.d_min)
        self.num_points = self.mge.num_points

    def min_points(self) -> int:
        return self.mge.min_points()

    def forward(self, points: torch.Tensor) -> dict:
        fg = self.mge(points)
        if self.dse is None:
            return {"features": fg, "seg_logits": None, "distance_factor": None, "geometric": fg, "dse": None}
        sem = self.dse(fg, points[..., :3])
        return {"features": torch.cat([fg, sem.features], -1), "seg_logits": sem.logits,
                "distance_factor": sem.distance_factor, "geometric": fg, "dse": sem}

    def loss_terms(self, out: dict, fg_labels: torch.Tensor) -> dict[str, torch.Tensor]:
        """The auxiliary loss and its parts (scalars ``loss``, ``seg_loss``, ``distance_loss``)."""
        if out["dse"] is None:
            zero = out["features"].new_zeros(())
            return {"loss": zero, "seg_loss": zero, "distance_loss": zero}
        return dse_loss(out["dse"], fg_labels, use_distance=self.mode == "mge_dse", **self.loss_kwargs)

    def loss(self, out: dict, fg_labels: torch.Tensor) -> torch.Tensor:
        """Scalar auxiliary loss for the mode: eq. 8 + distance cross-entropy (``mge_dse``; eq. 8
        with the normalised ``d`` alone with ``distance_target="learned"``), focal loss
        (``mge_dse_nod``) or 0 (``mge``). ``fg_labels [B, N]``: 1 / 0, ``< 0`` ignored."""
        return self.loss_terms(out, fg_labels)["loss"]
