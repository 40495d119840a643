"""OpenPCDet adapter: the PointeNet plug-in (MGE + DSE, §3.5) inside an OpenPCDet point-based detector.

OpenPCDet (``pcdet``) is optional: this module imports without it, and everything except
:func:`register` (and building :class:`PointeNetBackbone` from a config without an explicit
registry) is plain PyTorch code that runs without it.

- :class:`PointeNetBackboneWrapper` runs any OpenPCDet point backbone (e.g. ``PointNet2MSG``),
  then :class:`~pointenet.models.scene.PointeNetPlugin` on the raw points of every frame, and
  appends the plug-in features to ``batch_dict["point_features"]`` row by row (eq. 1 of the paper:
  the detector's point features are concatenated with ``concat(f^g, f^s)``). It keeps the plug-in
  output for :meth:`~PointeNetBackboneWrapper.get_loss`, the DSE loss.
- :class:`PointeNetBackbone` is the same module with OpenPCDet's backbone constructor
  ``(model_cfg, input_channels, **kwargs)``: the config names the wrapped backbone
  (``BASE_NAME``) and the plug-in (``POINTENET``).
- :class:`DSELossMixin` / :func:`add_dse_loss` give a detector (class or instance) a
  ``get_training_loss`` that adds the DSE loss to the detector's own losses;
  ``PointRCNNWithDSE`` is ``add_dse_loss(pcdet's PointRCNN)``.
- :func:`register` adds ``PointeNetBackbone`` to ``pcdet.models.backbones_3d.__all__`` and
  ``PointRCNNWithDSE`` to ``pcdet.models.detectors.__all__``: call it before ``build_network``.

Batch layout (OpenPCDet's): ``points [T_raw, 1 + F]`` = ``(batch_idx, x, y, z, intensity, ...)``
in the LiDAR frame, ``point_coords [T, 4]`` = ``(batch_idx, x, y, z)`` and ``point_features
[T, C]`` from the backbone, ``gt_boxes [B, M, 8]`` = ``(x, y, z, dx, dy, dz, heading, class)``
with zero rows as padding. Rows of ``point_coords`` are matched to raw points by batch index
and order: the ``j``-th ``point_coords`` row of frame ``b`` receives the plug-in features of the
``j``-th raw point of frame ``b``. PointNet2MSG returns its input points in their input order,
so this is exact for PointRCNN; a backbone that returns a different number of points per frame
gets a ``ValueError`` (and, with ``check_coords``, one that reorders or moves them).

OpenPCDet's ``adam_onecycle`` optimizer (PointRCNN's default) collects parameters only from
modules without submodules; every parameter of the plug-in lives in such a module, and the
wrapper checks it (:func:`non_leaf_parameters`).

Not tested against a real OpenPCDet install here: the tests use stand-ins with OpenPCDet's
batch-dict layout and registry shape (``docs/openpcdet.md``).
"""

from __future__ import annotations

import importlib.util
from importlib import resources
from pathlib import Path

import torch
from torch import nn

from ..models.scene import PointeNetPlugin
from ..nn.dse import DSEOutput
from ..ops.boxes import enlarge_boxes, points_in_boxes

#: The message of the ImportError raised when OpenPCDet is needed but absent.
INSTALL_HINT = ("OpenPCDet (module 'pcdet') is not importable: pip install pcdet / OpenPCDet "
                "(build it from https://github.com/open-mmlab/OpenPCDet: `pip install -r requirements.txt && "
                "python setup.py develop`) to use pointenet.integrations.openpcdet.register()")
#: Registry names added by :func:`register`.
BACKBONE_NAME = "PointeNetBackbone"
DETECTOR_NAME = "PointRCNNWithDSE"
#: How the plug-in sees the frames of a batch: ``auto`` stacks them into one ``[B, N, F]`` call
#: when every frame has the same number of points and loops over frames otherwise; ``batch``
#: always stacks (error if counts differ); ``loop`` always runs one frame at a time.
FRAME_MODES = ("auto", "batch", "loop")
#: Keys of the ``POINTENET`` block of a ``PointeNetBackbone`` config.
CONFIG_KEYS = ("MODE", "SIZE", "IN_CHANNELS", "ARGS", "LOSS_WEIGHT", "LABEL_MARGIN", "FRAMES", "CHECK_COORDS")
#: The YAML snippet shipped with the package (see :func:`snippet_path`).
SNIPPET = "openpcdet_pointrcnn.yaml"

_DSE_FIELDS = ("features", "logits", "prob", "distance_factor", "distance_logits", "distance_target")


# ------------------------------------------------------------------------------------- labels


def _frame_rows(batch_idx: torch.Tensor, batch_size: int, name: str) -> list[torch.Tensor]:
    """Row indices of each frame, in row order: ``batch_idx [T]`` -> ``batch_size`` int64 tensors."""
    idx = batch_idx.detach()
    idx = idx.round().long() if idx.is_floating_point() else idx.long()
    if idx.numel() and (idx.min() < 0 or idx.max() >= batch_size):
        raise ValueError(f"{name} has batch indices outside [0, {batch_size}) (batch_size={batch_size}): "
                         f"got {int(idx.min())}..{int(idx.max())}")
    return [torch.nonzero(idx == b).squeeze(1) for b in range(batch_size)]


def foreground_from_cls_labels(labels: torch.Tensor) -> torch.Tensor:
    """Binary DSE targets from OpenPCDet point-head labels.

    ``labels [T]`` (``point_cls_labels``: class index > 0 foreground, 0 background, -1 ignored)
    -> ``[T]`` int64 ``1`` / ``0`` / ``-1``.
    """
    labels = labels.detach().reshape(-1)
    one, zero = torch.ones_like(labels, dtype=torch.long), torch.zeros_like(labels, dtype=torch.long)
    return torch.where(labels > 0, one, torch.where(labels < 0, -one, zero))


def foreground_from_gt_boxes(point_coords: torch.Tensor, gt_boxes: torch.Tensor, margin: float = 0.0,
                             batch_size: int | None = None) -> torch.Tensor:
    """Binary DSE targets from ground-truth boxes: a point inside any box of its frame is foreground.

    Args:
        point_coords: ``[T, 4]`` float ``(batch_idx, x, y, z)`` (extra columns are ignored).
        gt_boxes: ``[B, M, 7+]`` float boxes ``(x, y, z, dx, dy, dz, heading[, ..., class])`` (the
            box centre is the geometric centre, OpenPCDet's convention). Padding rows (a zero size,
            or class ``<= 0`` in the last column when there are more than 7 columns) are skipped.
        margin: metres added to each box's ``dx, dy, dz``; points inside the enlarged box but not
            the box itself are ignored (``-1``), like the point head's ``GT_EXTRA_WIDTH``.
        batch_size: frames (default ``gt_boxes.shape[0]``).

    Returns:
        ``[T]`` int64 ``1`` (inside a box), ``0``, ``-1`` (in the margin).
    """
    if point_coords.dim() != 2 or point_coords.shape[1] < 4:
        raise ValueError(f"point_coords must be [T, 4] (batch_idx, x, y, z), got {list(point_coords.shape)}")
    if gt_boxes.dim() != 3 or gt_boxes.shape[2] < 7:
        raise ValueError(f"gt_boxes must be [B, M, 7+] (x, y, z, dx, dy, dz, heading[, class]), "
                         f"got {list(gt_boxes.shape)}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    B = gt_boxes.shape[0] if batch_size is None else int(batch_size)
    if gt_boxes.shape[0] < B:
        raise ValueError(f"gt_boxes has {gt_boxes.shape[0]} frames but batch_size is {B}")
    out = torch.zeros(point_coords.shape[0], dtype=torch.long, device=point_coords.device)
    for b, rows in enumerate(_frame_rows(point_coords[:, 0], B, "point_coords")):
        boxes = gt_boxes[b].detach()
        valid = (boxes[:, 3:6] > 0).all(1)
        if boxes.shape[1] > 7:
            valid &= boxes[:, -1] > 0
        boxes = boxes[valid, :7].to(point_coords.dtype if point_coords.is_floating_point() else torch.float32)
        if not len(rows) or not len(boxes):
            continue
        xyz = point_coords[rows, 1:4].detach().to(boxes.dtype)
        inside = points_in_boxes(xyz, boxes).any(1)
        lab = inside.long()
        if margin > 0:
            near = points_in_boxes(xyz, enlarge_boxes(boxes, margin)).any(1)
            lab = torch.where(near & ~inside, torch.full_like(lab, -1), lab)
        out[rows] = lab
    return out


# ------------------------------------------------------- the backbone wrapper (plain PyTorch)


def non_leaf_parameters(module: nn.Module) -> list[str]:
    """Names of the parameters held by a module that also has submodules.

    OpenPCDet's ``adam_onecycle`` / ``adam_cosineanneal`` optimizers step only the parameters of
    modules without children, so these would get gradients but never change.
    """
    return [f"{name}.{p}" if name else p for name, m in module.named_modules()
            if next(m.children(), None) is not None for p, _ in m.named_parameters(recurse=False)]


class PointeNetBackboneWrapper(nn.Module):
    """An OpenPCDet point backbone followed by the PointeNet plug-in on the raw points.

    ``forward(batch_dict)`` runs ``backbone(batch_dict)`` (which must fill ``point_features
    [T, C]`` or ``[B, N, C]`` and ``point_coords [T, 4]``), then ``plugin`` on every frame's raw
    points ``batch_dict["points"][rows of frame b, 1 : 1 + plugin in_channels]`` (xyz, then the
    intensity when the plug-in takes 4 channels), and replaces ``point_features`` by
    ``concat(point_features, plug-in features)`` (``[T, C + plugin.out_channels]``, rows aligned
    with ``point_coords``). With a DSE it also sets ``batch_dict["pointenet_seg_logits"] [T]``
    (foreground logits, aligned with ``point_coords``). The plug-in output (in ``point_coords``
    row order) and the batch dict are kept in ``forward_ret_dict`` for :meth:`get_loss`.

    Args:
        backbone: the wrapped point backbone (an ``nn.Module`` taking and returning the batch dict),
            or None when ``batch_dict`` already holds ``point_features`` / ``point_coords``.
        plugin: the :class:`~pointenet.models.scene.PointeNetPlugin`.
        base_channels: ``C`` (default ``backbone.num_point_features``).
        loss_weight: factor of the DSE loss in :meth:`get_loss`.
        label_margin: margin (metres) of :func:`foreground_from_gt_boxes` when the labels come
            from ``gt_boxes``.
        frames: one of :data:`FRAME_MODES`. With BatchNorm in training mode a stacked call and a
            per-frame loop give (slightly) different features; in eval mode they agree.
        check_coords: check that each frame's ``point_coords`` xyz equal its raw points' xyz
            (``coord_atol``), so that a backbone which reorders points fails loudly.

    Attributes:
        num_point_features: ``C + plugin.out_channels`` (OpenPCDet reads it to size the heads).
    """

    def __init__(self, backbone: nn.Module | None, plugin: PointeNetPlugin, base_channels: int | None = None,
                 loss_weight: float = 1.0, label_margin: float = 0.0, frames: str = "auto",
                 check_coords: bool = True, coord_atol: float = 1e-4):
        super().__init__()
        if frames not in FRAME_MODES:
            raise ValueError(f"unknown frames mode {frames!r}; choose one of {FRAME_MODES}")
        if base_channels is None:
            base_channels = getattr(backbone, "num_point_features", None)
            if base_channels is None:
                raise ValueError("the wrapped backbone has no num_point_features attribute: pass base_channels")
        if loss_weight < 0 or label_margin < 0:
            raise ValueError(f"loss_weight and label_margin must be >= 0, got {loss_weight}, {label_margin}")
        stuck = non_leaf_parameters(plugin)
        if stuck:
            raise ValueError(f"plug-in parameters {stuck} sit in modules with submodules: OpenPCDet's "
                             f"adam_onecycle optimizer would never update them")
        self.backbone, self.plugin = backbone, plugin
        self.base_channels = int(base_channels)
        self.num_point_features = self.base_channels + plugin.out_channels
        if hasattr(backbone, "backbone_channels"):
            self.backbone_channels = backbone.backbone_channels
        self.loss_weight, self.label_margin = float(loss_weight), float(label_margin)
        self.frames, self.check_coords, self.coord_atol = frames, bool(check_coords), float(coord_atol)
        self.forward_ret_dict: dict = {}
        self.label_source: str | None = None

    # -------------------------------------------------------------------------------- forward
    def forward(self, batch_dict: dict) -> dict:
        if self.backbone is not None:
            batch_dict = self.backbone(batch_dict)
        missing = [k for k in ("batch_size", "points", "point_coords", "point_features") if k not in batch_dict]
        if missing:
            raise KeyError(f"batch_dict lacks {missing}: the wrapped backbone must fill point_coords and "
                           f"point_features (as OpenPCDet's PointNet2MSG does)")
        points, coords, feats = batch_dict["points"], batch_dict["point_coords"], batch_dict["point_features"]
        B = int(batch_dict["batch_size"])
        cin = self.plugin.mge.in_channels
        if points.dim() != 2 or points.shape[1] < 1 + cin:
            raise ValueError(f"batch_dict['points'] must be [T, 1 + {cin}+] (batch_idx, x, y, z"
                             f"{', intensity' if cin == 4 else ''}, ...), got {list(points.shape)}")
        if coords.dim() != 2 or coords.shape[1] < 4:
            raise ValueError(f"batch_dict['point_coords'] must be [T, 4] (batch_idx, x, y, z), "
                             f"got {list(coords.shape)}")
        raw_rows = _frame_rows(points[:, 0], B, "batch_dict['points']")
        coord_rows = _frame_rows(coords[:, 0], B, "batch_dict['point_coords']")
        for b, (r, c) in enumerate(zip(raw_rows, coord_rows)):
            if len(r) != len(c):
                raise ValueError(f"frame {b}: {len(r)} raw points but {len(c)} point_coords rows from the backbone; "
                                 f"PointeNetBackbone appends the plug-in features of the raw points and needs a "
                                 f"backbone that returns every input point (as PointNet2MSG does)")
            if self.check_coords and len(r) and not torch.allclose(
                    points[r, 1:4].detach().to(coords.dtype), coords[c, 1:4].detach(), rtol=0.0, atol=self.coord_atol):
                raise ValueError(f"frame {b}: point_coords xyz differ from the raw points' xyz row by row; rows are "
                                 f"matched by batch index and order, so the backbone must keep its input points in "
                                 f"order (pass check_coords=False / CHECK_COORDS: False to skip this check)")
        order = torch.cat(coord_rows)
        if order.numel() != coords.shape[0]:
            raise ValueError(f"point_coords has {coords.shape[0]} rows but only {order.numel()} belong to frames "
                             f"0..{B - 1}")
        rows = self._plugin_rows([points[r, 1:1 + cin] for r in raw_rows])   # frame-concatenated order
        inv = torch.empty_like(order)
        inv[order] = torch.arange(order.numel(), device=order.device)
        flat = {k: (None if v is None else v[inv]) for k, v in rows.items()}   # point_coords order
        out = _as_plugin_output(flat)
        extra = flat["features"].to(feats.dtype)
        if feats.dim() == 2 and feats.shape[0] == coords.shape[0]:
            batch_dict["point_features"] = torch.cat([feats, extra], 1)
        elif feats.dim() == 3 and feats.shape[0] * feats.shape[1] == coords.shape[0]:
            batch_dict["point_features"] = torch.cat([feats, extra.view(*feats.shape[:2], -1)], 2)
        else:
            raise ValueError(f"point_features {list(feats.shape)} do not have one row per point_coords row "
                             f"({coords.shape[0]})")
        if out["seg_logits"] is not None:
            batch_dict["pointenet_seg_logits"] = out["seg_logits"][0]
        self.forward_ret_dict = {"plugin": out, "batch_dict": batch_dict}
        return batch_dict

    def _plugin_rows(self, frames: list[torch.Tensor]) -> dict[str, torch.Tensor | None]:
        """The plug-in on each frame ``[n_b, F]``; per-row outputs concatenated frame after frame."""
        counts = [len(f) for f in frames]
        stack = self.frames == "batch" or (self.frames == "auto" and len(set(counts)) == 1)
        if self.frames == "batch" and len(set(counts)) > 1:
            raise ValueError(f"frames='batch' needs the same number of points in every frame, got {counts}")
        if stack:
            outs = [self.plugin(torch.stack(frames))]
        else:
            outs = [self.plugin(f.unsqueeze(0)) for f in frames]

        def cat(get) -> torch.Tensor | None:
            parts = [get(o) for o in outs]
            if parts[0] is None:
                return None
            return torch.cat([p.reshape(-1, *p.shape[2:]) for p in parts])

        rows = {"features": cat(lambda o: o["features"]), "geometric": cat(lambda o: o["geometric"])}
        for f in _DSE_FIELDS:
            rows["dse_" + f] = cat(lambda o, f=f: None if o["dse"] is None else getattr(o["dse"], f))
        return rows

    # ----------------------------------------------------------------------------------- loss
    def foreground_labels(self, labels: torch.Tensor | None = None, point_head: nn.Module | None = None) -> torch.Tensor:
        """DSE targets ``[T]`` (1 / 0 / -1, ``point_coords`` order) of the last forward.

        Taken from, in order: ``labels`` (OpenPCDet point labels ``[T]``: > 0 foreground, < 0
        ignored); ``batch_dict["point_cls_labels"]``; ``point_head.forward_ret_dict
        ["point_cls_labels"]`` (where OpenPCDet's point heads keep them); points in
        ``batch_dict["gt_boxes"]`` (:func:`foreground_from_gt_boxes` with ``label_margin``).
        ``label_source`` records which one was used.
        """
        bd = self._last()["batch_dict"]
        T = bd["point_coords"].shape[0]
        head_ret = getattr(point_head, "forward_ret_dict", None) or {}
        for source, lab in (("labels", labels), ("batch_dict", bd.get("point_cls_labels")),
                            ("point_head", head_ret.get("point_cls_labels"))):
            if lab is not None:
                if lab.numel() != T:
                    raise ValueError(f"point_cls_labels ({source}) have {lab.numel()} entries but point_coords has "
                                     f"{T} rows")
                self.label_source = source
                return foreground_from_cls_labels(lab).to(bd["point_coords"].device)
        if bd.get("gt_boxes") is not None:
            self.label_source = "gt_boxes"
            return foreground_from_gt_boxes(bd["point_coords"], bd["gt_boxes"], self.label_margin,
                                            int(bd["batch_size"]))
        raise ValueError("no foreground labels for the DSE loss: pass labels, or run a point head that assigns "
                         "point_cls_labels, or provide batch_dict['gt_boxes']")

    def get_loss(self, tb_dict: dict | None = None, labels: torch.Tensor | None = None,
                 point_head: nn.Module | None = None) -> tuple[torch.Tensor, dict]:
        """The weighted DSE loss of the last forward, OpenPCDet style: ``(loss, tb_dict)``.

        ``loss = loss_weight * plugin.loss(output, foreground labels)`` (0 in ``mge`` mode); labels
        as in :meth:`foreground_labels`. ``tb_dict`` gains ``pointenet_loss``,
        ``pointenet_seg_loss`` and ``pointenet_distance_loss`` (floats).
        """
        out = self._last()["plugin"]
        fg = self.foreground_labels(labels, point_head)
        terms = self.plugin.loss_terms(out, fg.unsqueeze(0))
        loss = terms["loss"] * self.loss_weight
        tb_dict = {} if tb_dict is None else tb_dict
        tb_dict.update(pointenet_loss=float(loss.detach()), pointenet_seg_loss=float(terms["seg_loss"].detach()),
                       pointenet_distance_loss=float(terms["distance_loss"].detach()))
        return loss, tb_dict

    def _last(self) -> dict:
        if not self.forward_ret_dict:
            raise RuntimeError("no plug-in output: run forward(batch_dict) before asking for the DSE loss")
        return self.forward_ret_dict


def _as_plugin_output(flat: dict[str, torch.Tensor | None]) -> dict:
    """Per-row tensors ``[T, ...]`` -> a :class:`PointeNetPlugin` output of one "frame" ``[1, T, ...]``."""
    def u(t):
        return None if t is None else t.unsqueeze(0)

    dse = None
    if flat["dse_logits"] is not None:
        dse = DSEOutput(**{f: u(flat["dse_" + f]) for f in _DSE_FIELDS})
    return {"features": u(flat["features"]), "seg_logits": None if dse is None else dse.logits,
            "distance_factor": None if dse is None else dse.distance_factor, "geometric": u(flat["geometric"]),
            "dse": dse}


# ------------------------------------------------------------------- OpenPCDet-facing classes


def _get(cfg, key: str, default=None):
    if cfg is None:
        return default
    if isinstance(cfg, dict):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def _plain(obj):
    """EasyDict / dict / list trees -> plain dicts and lists (keyword arguments of the plug-in)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _install_message(err: ImportError) -> str:
    """The install hint, plus the original error when pcdet is installed but fails to import
    (e.g. its compiled CUDA ops are missing)."""
    try:
        found = importlib.util.find_spec("pcdet") is not None
    except (ImportError, ValueError):
        found = False
    return f"{INSTALL_HINT} [pcdet is installed but failed to import: {err}]" if found else INSTALL_HINT


def _pcdet_backbones() -> dict:
    try:
        from pcdet.models import backbones_3d
    except ImportError as e:
        raise ImportError(_install_message(e)) from e
    return backbones_3d.__all__


class PointeNetBackbone(PointeNetBackboneWrapper):
    """:class:`PointeNetBackboneWrapper` built from an OpenPCDet ``BACKBONE_3D`` config.

    Config keys (beside those of the wrapped backbone, which gets the same config):

    - ``BASE_NAME``: the wrapped backbone's registry name (default ``PointNet2MSG``);
    - ``POINTENET``: ``MODE`` (``mge`` | ``mge_dse`` | ``mge_dse_nod``, default ``mge_dse``),
      ``SIZE`` (``kitti`` | ``slim``, default ``kitti``), ``IN_CHANNELS`` (3 or 4; default 4 when
      the points carry an intensity), ``ARGS`` (more :class:`PointeNetPlugin` keyword arguments,
      lower case, e.g. ``{mge: {k: 16}, dse: {max_range: 70.0}}``), ``LOSS_WEIGHT`` (1.0),
      ``LABEL_MARGIN`` (0.0), ``FRAMES`` (``auto``), ``CHECK_COORDS`` (True).

    Args:
        model_cfg: the ``BACKBONE_3D`` config (EasyDict or dict).
        input_channels: point feature channels without the batch index (4 for KITTI x, y, z, intensity).
        backbones: the registry to take ``BASE_NAME`` from (default ``pcdet.models.backbones_3d.__all__``).
        kwargs: passed to the wrapped backbone (``grid_size``, ``voxel_size``, ``point_cloud_range``).
    """

    def __init__(self, model_cfg, input_channels: int, backbones: dict | None = None, **kwargs):
        base_name = _get(model_cfg, "BASE_NAME", "PointNet2MSG")
        if base_name == BACKBONE_NAME:
            raise ValueError(f"BASE_NAME must name the wrapped backbone, not {BACKBONE_NAME} itself")
        registry = _pcdet_backbones() if backbones is None else backbones
        if base_name not in registry:
            raise ValueError(f"unknown BASE_NAME {base_name!r}; registered backbones: {sorted(registry)}")
        pc = _plain(_get(model_cfg, "POINTENET", None) or {})
        unknown = sorted(set(pc) - set(CONFIG_KEYS))
        if unknown:
            raise ValueError(f"unknown POINTENET key(s) {unknown}; known: {list(CONFIG_KEYS)}")
        in_ch = int(pc.get("IN_CHANNELS", 4 if input_channels >= 4 else 3))
        if in_ch > input_channels:
            raise ValueError(f"POINTENET.IN_CHANNELS={in_ch} but the points carry only {input_channels} channels")
        base = registry[base_name](model_cfg=model_cfg, input_channels=input_channels, **kwargs)
        plugin = PointeNetPlugin(mode=pc.get("MODE", "mge_dse"), size=pc.get("SIZE", "kitti"), in_channels=in_ch,
                                 **(pc.get("ARGS") or {}))
        super().__init__(base, plugin, loss_weight=float(pc.get("LOSS_WEIGHT", 1.0)),
                         label_margin=float(pc.get("LABEL_MARGIN", 0.0)), frames=pc.get("FRAMES", "auto"),
                         check_coords=bool(pc.get("CHECK_COORDS", True)))
        self.model_cfg = model_cfg


def find_pointenet_backbone(detector: nn.Module) -> PointeNetBackboneWrapper:
    """The :class:`PointeNetBackboneWrapper` of a detector (``backbone_3d`` or any sub-module)."""
    mod = getattr(detector, "backbone_3d", None)
    if isinstance(mod, PointeNetBackboneWrapper):
        return mod
    for m in detector.modules():
        if isinstance(m, PointeNetBackboneWrapper):
            return m
    raise ValueError(f"{type(detector).__name__} has no PointeNet backbone: set MODEL.BACKBONE_3D.NAME: "
                     f"{BACKBONE_NAME} (and call pointenet.integrations.openpcdet.register())")


def check_roi_head(detector: nn.Module) -> None:
    """Raise ``ValueError`` when a PointRCNN head cannot take the widened point features.

    OpenPCDet's ``PointRCNNHead`` concatenates ``XYZ_UP_LAYER[-1]`` channels with the pooled point
    features and merges them down to ``XYZ_UP_LAYER[-1]``: it only works when ``XYZ_UP_LAYER[-1]``
    equals ``num_point_features``, which the plug-in raises by ``plugin.out_channels``.
    """
    roi = _get(_get(getattr(detector, "model_cfg", None), "ROI_HEAD"), "XYZ_UP_LAYER")
    name = _get(_get(getattr(detector, "model_cfg", None), "ROI_HEAD"), "NAME")
    if roi is None or name != "PointRCNNHead":
        return
    want = find_pointenet_backbone(detector).num_point_features
    if list(roi)[-1] != want:
        raise ValueError(f"ROI_HEAD.XYZ_UP_LAYER ends with {list(roi)[-1]} but the point features have {want} "
                         f"channels with the PointeNet plug-in: set XYZ_UP_LAYER: "
                         f"{[*list(roi)[:-1], want]}")


class DSELossMixin:
    """Mixin for an OpenPCDet detector: adds the PointeNet DSE loss to ``get_training_loss``.

    Put it first in the bases (``class MyDet(DSELossMixin, PointRCNN)``) or use
    :func:`add_dse_loss`. After building, it checks the ROI head (:func:`check_roi_head`). The loss
    added is :meth:`PointeNetBackboneWrapper.get_loss` with the labels of the detector's
    ``point_head`` (or ``gt_boxes``); ``tb_dict`` gains its ``pointenet_*`` entries.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        check_roi_head(self)

    def get_training_loss(self, *args, **kwargs):
        loss, tb_dict, disp_dict = super().get_training_loss(*args, **kwargs)
        extra, tb_dict = find_pointenet_backbone(self).get_loss(tb_dict, point_head=getattr(self, "point_head", None))
        return loss + extra, tb_dict, disp_dict


_WITH_DSE: dict[type, type] = {}


def add_dse_loss(detector):
    """A detector class, or an instance, whose ``get_training_loss`` adds the DSE loss.

    Given a class (e.g. pcdet's ``PointRCNN``) returns the subclass ``<Name>WithDSE`` (the same
    class object on every call); given a built detector, switches its class to that subclass,
    checks its ROI head and returns it.
    """
    cls = detector if isinstance(detector, type) else type(detector)
    if not issubclass(cls, DSELossMixin):
        if cls not in _WITH_DSE:
            _WITH_DSE[cls] = type(f"{cls.__name__}WithDSE", (DSELossMixin, cls),
                                  {"__module__": __name__, "__doc__": f"{cls.__name__} + the PointeNet DSE loss."})
        cls = _WITH_DSE[cls]
    if isinstance(detector, type):
        return cls
    detector.__class__ = cls
    check_roi_head(detector)
    return detector


def register() -> dict[str, type]:
    """Add ``PointeNetBackbone`` and ``PointRCNNWithDSE`` to OpenPCDet's registries.

    Call it before ``pcdet.models.build_network``; calling it again is harmless. Returns the
    registered ``{name: class}``. Raises ``ImportError`` (pip install pcdet / OpenPCDet) when
    OpenPCDet is not importable.
    """
    try:
        from pcdet.models import backbones_3d, detectors
    except ImportError as e:
        raise ImportError(_install_message(e)) from e
    backbones_3d.__all__[BACKBONE_NAME] = PointeNetBackbone
    detector = add_dse_loss(detectors.__all__["PointRCNN"])
    detectors.__all__[DETECTOR_NAME] = detector
    return {BACKBONE_NAME: PointeNetBackbone, DETECTOR_NAME: detector}


def convert_state_dict(state_dict: dict, prefix: str = "backbone_3d.") -> dict:
    """Rename a plain detector's backbone weights for the wrapped backbone.

    The wrapper holds the original backbone as ``backbone``, so ``backbone_3d.SA_modules...``
    becomes ``backbone_3d.backbone.SA_modules...``; keys already wrapped (``backbone.`` or
    ``plugin.`` after the prefix) and other keys are kept. Use it on an OpenPCDet checkpoint's
    ``model_state`` before fine-tuning a pre-trained PointRCNN with the plug-in.
    """
    out = {}
    for k, v in state_dict.items():
        if k.startswith(prefix) and not k[len(prefix):].startswith(("backbone.", "plugin.")):
            k = prefix + "backbone." + k[len(prefix):]
        out[k] = v
    return out


def snippet_path() -> Path:
    """Path of the shipped YAML snippet (PointRCNN config with the plug-in switched on)."""
    return Path(str(resources.files(__package__).joinpath(SNIPPET)))
