"""The OpenPCDet adapter (pointenet.integrations.openpcdet) without OpenPCDet: stand-in modules with
OpenPCDet's batch-dict layout (points [T, 5] = batch_idx, x, y, z, intensity; point_coords [T, 4];
point_features [T, C]; gt_boxes [B, M, 8]) and registry shape (dicts named __all__)."""

import re
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch
import yaml
from torch import nn

from pointenet.integrations import openpcdet as op
from pointenet.models.scene import PointeNetPlugin
from pointenet.nn.dse import DSEOutput
from pointenet.ops.boxes import enlarge_boxes, points_in_boxes

TINY = dict(num_points=512, embed_dim=12, k=8, reducers=(4, 4, 4), dim_expansion=(2, 2, 1), blocks=(1, 1, 1),
            surface_neighbours=(8, 8, None), decoder_dims=(48, 32, 32), decoder_blocks=(0, 1, 1))
C = 16


class FakeMSG(nn.Module):
    """Fills point_features / point_coords like PointNet2MSG: one output row per input point, in the
    input order per frame. ``frame_order`` lists the frames in output order (PointNet2MSG: 0, 1, ...);
    ``drop`` / ``flip`` make broken backbones for the error tests."""

    def __init__(self, model_cfg=None, input_channels=4, frame_order=None, drop=0, flip=False, **kwargs):
        super().__init__()
        self.model_cfg, self.kwargs = model_cfg, kwargs
        self.lin = nn.Linear(input_channels, C)
        self.num_point_features = C
        self.frame_order, self.drop, self.flip = frame_order, drop, flip

    def forward(self, batch_dict):
        pts = batch_dict["points"]
        order = self.frame_order or list(range(batch_dict["batch_size"]))
        rows = []
        for b in order:
            r = torch.nonzero(pts[:, 0] == b).squeeze(1)
            r = r[self.drop:]
            rows.append(r.flip(0) if self.flip else r)
        rows = torch.cat(rows)
        batch_dict["point_features"] = torch.relu(self.lin(pts[rows, 1:]))
        batch_dict["point_coords"] = pts[rows, :4].clone()
        return batch_dict


def make_points(counts, seed=0):
    g = torch.Generator().manual_seed(seed)
    frames = []
    for n in counts:
        xyz = torch.rand(n, 3, generator=g) * torch.tensor([30.0, 20.0, 3.0]) - torch.tensor([0.0, 10.0, 2.0])
        frames.append(torch.cat([xyz, torch.rand(n, 1, generator=g)], 1))
    points = torch.cat([torch.cat([torch.full((len(f), 1), float(b)), f], 1) for b, f in enumerate(frames)])
    return frames, points


def batch(points, B, **extra):
    return {"batch_size": B, "points": points.clone(), **extra}


def make_plugin(mode="mge_dse", seed=0):
    torch.manual_seed(seed)
    plugin = PointeNetPlugin(mode=mode, size="slim", in_channels=4, mge=TINY).eval()
    if plugin.dse is not None:   # spread the logits (the prior init makes them nearly constant)
        with torch.no_grad():
            plugin.dse.classifier.weight.normal_(0.0, 2.0)
            plugin.dse.classifier.bias.zero_()
    return plugin


def make_wrapper(mode="mge_dse", seed=0, **kwargs):
    backbone_kwargs = {k: kwargs.pop(k) for k in ("frame_order", "drop", "flip") if k in kwargs}
    torch.manual_seed(seed + 1)
    fake = FakeMSG(**backbone_kwargs).eval()
    return op.PointeNetBackboneWrapper(fake, make_plugin(mode, seed), **kwargs).eval()


@torch.no_grad()
def test_features_appended_and_row_aligned():
    frames, points = make_points([300, 200])
    w = make_wrapper(frame_order=[1, 0])            # the backbone lists frame 1 first: match on batch index
    ref = w.backbone(batch(points, 2))
    base_feats, coords = ref["point_features"].clone(), ref["point_coords"].clone()
    out = w(batch(points, 2))
    P = w.plugin.out_channels
    assert w.num_point_features == C + P == C + 48
    feats = out["point_features"]
    assert feats.shape == (500, C + P)
    assert torch.equal(out["point_coords"], coords)
    assert torch.equal(feats[:, :C], base_feats)
    for b, f in enumerate(frames):                  # oracle: the plug-in on each frame alone
        o = w.plugin(f.unsqueeze(0))
        rows = torch.nonzero(coords[:, 0] == b).squeeze(1)
        assert torch.allclose(feats[rows, C:], o["features"][0], atol=1e-5)
        assert torch.allclose(out["pointenet_seg_logits"][rows], o["seg_logits"][0], atol=1e-5)
    assert w.label_source is None


@torch.no_grad()
def test_equal_counts_stack_and_loop_agree_in_eval():
    _, points = make_points([256, 256], seed=1)
    w = make_wrapper(frames="batch")
    a = w(batch(points, 2))["point_features"]
    w.frames = "loop"
    b = w(batch(points, 2))["point_features"]
    assert torch.allclose(a, b, atol=1e-5)
    _, uneven = make_points([256, 200], seed=1)
    w.frames = "batch"
    with pytest.raises(ValueError, match="same number of points"):
        w(batch(uneven, 2))


def test_three_dim_point_features():
    _, points = make_points([200, 200], seed=2)

    class Batched(FakeMSG):
        def forward(self, batch_dict):
            bd = super().forward(batch_dict)
            bd["point_features"] = bd["point_features"].view(2, 200, C)
            return bd

    torch.manual_seed(0)
    w = op.PointeNetBackboneWrapper(Batched().eval(), make_plugin()).eval()
    with torch.no_grad():
        out = w(batch(points, 2))
    assert out["point_features"].shape == (2, 200, C + w.plugin.out_channels)


def test_mismatched_rows_raise():
    _, points = make_points([200, 180])
    with pytest.raises(ValueError, match="raw points but"):
        make_wrapper(drop=3)(batch(points, 2))
    with pytest.raises(ValueError, match="differ from the raw points"):
        make_wrapper(flip=True)(batch(points, 2))
    with torch.no_grad():                              # the check can be switched off
        make_wrapper(flip=True, check_coords=False)(batch(points, 2))
    with pytest.raises(KeyError, match="point_features"):
        op.PointeNetBackboneWrapper(None, make_plugin(), base_channels=C)(batch(points, 2))
    with pytest.raises(ValueError, match="batch indices outside"):
        make_wrapper()(batch(points, 1))
    with pytest.raises(ValueError, match="base_channels"):
        op.PointeNetBackboneWrapper(nn.Identity(), make_plugin())
    with pytest.raises(ValueError, match="frames"):
        make_wrapper(frames="sometimes")


def cls_labels(T, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(-1, 4, (T,), generator=g)      # -1 ignored, 0 background, 1..3 classes


def test_foreground_from_cls_labels():
    lab = torch.tensor([-1, 0, 1, 2, 3, 0, -1])
    assert op.foreground_from_cls_labels(lab).tolist() == [-1, 0, 1, 1, 1, 0, -1]


def test_dse_loss_equals_plugin_loss_equal_counts():
    frames, points = make_points([256, 256], seed=3)
    w = make_wrapper(loss_weight=0.5)
    out = w(batch(points, 2))
    labels = cls_labels(512)
    loss, tb = w.get_loss({"point_loss_cls": 1.0}, labels=labels)
    with torch.no_grad():
        o = w.plugin(torch.stack(frames))
        ref = w.plugin.loss(o, op.foreground_from_cls_labels(labels).view(2, 256))
    assert torch.isfinite(loss)
    assert torch.allclose(loss, 0.5 * ref, rtol=1e-5, atol=1e-6)
    assert tb["point_loss_cls"] == 1.0 and tb["pointenet_loss"] == pytest.approx(float(loss.detach()))
    assert {"pointenet_seg_loss", "pointenet_distance_loss"} <= set(tb)
    assert w.label_source == "labels"
    loss.backward()
    grads = [p.grad for p in w.plugin.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert out["point_features"].requires_grad


@pytest.mark.parametrize("mode,frame_order", [("mge_dse", [0, 1]), ("mge_dse_nod", [0, 1]), ("mge_dse", [1, 0])])
def test_dse_loss_uneven_frames_and_label_sources(mode, frame_order):
    frames, points = make_points([300, 200], seed=4)
    w = make_wrapper(mode, frame_order=frame_order)   # labels follow point_coords rows
    labels = cls_labels(500, seed=1)

    class Head(nn.Module):
        forward_ret_dict = {"point_cls_labels": labels}

    w(batch(points, 2))
    loss_head, _ = w.get_loss(point_head=Head())
    assert w.label_source == "point_head"
    w(batch(points, 2, point_cls_labels=labels))
    loss_bd, _ = w.get_loss()
    assert w.label_source == "batch_dict"
    with torch.no_grad():                             # oracle: per-frame outputs, concatenated
        outs = [w.plugin(frames[b].unsqueeze(0)) for b in frame_order]
        dse = DSEOutput(**{k: (None if getattr(outs[0]["dse"], k) is None
                               else torch.cat([getattr(o["dse"], k) for o in outs], 1))
                           for k in ("features", "logits", "prob", "distance_factor", "distance_logits",
                                     "distance_target")})
        ref = w.plugin.loss({"features": None, "dse": dse}, op.foreground_from_cls_labels(labels)[None])
    assert torch.isfinite(ref)
    assert torch.allclose(loss_head, ref, rtol=1e-5, atol=1e-6)
    assert torch.allclose(loss_bd, ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="entries"):
        w.get_loss(labels=labels[:10])


def test_training_mode_loss_is_finite():
    _, points = make_points([256, 256], seed=5)
    w = make_wrapper().train()
    w(batch(points, 2))
    loss, _ = w.get_loss(labels=cls_labels(512))
    assert torch.isfinite(loss)
    loss.backward()


def test_mge_mode_has_no_loss():
    _, points = make_points([200, 200], seed=6)
    w = make_wrapper("mge")
    with torch.no_grad():
        out = w(batch(points, 2))
    assert out["point_features"].shape[1] == C + 32 and "pointenet_seg_logits" not in out
    assert float(w.get_loss(labels=cls_labels(400))[0]) == 0.0


def gt_boxes_for(frames):
    """[2, 3, 8] boxes around chosen points of each frame; frame 1 has one padding row."""
    boxes = torch.zeros(2, 3, 8)
    for b, f in enumerate(frames):
        for j, i in enumerate([5, 50, 120][: 3 - b]):
            x, y, z = f[i, :3].tolist()
            boxes[b, j] = torch.tensor([x + 0.3, y - 0.2, z, 4.0, 2.0, 1.6, 0.4 * j, 1 + j])
    return boxes


def test_labels_from_gt_boxes():
    frames, points = make_points([300, 200], seed=7)
    gt = gt_boxes_for(frames)
    w = make_wrapper(frame_order=[1, 0])
    out = w(batch(points, 2, gt_boxes=gt))
    fg = w.foreground_labels()
    assert w.label_source == "gt_boxes"
    coords = out["point_coords"]
    for b in range(2):
        rows = torch.nonzero(coords[:, 0] == b).squeeze(1)
        valid = gt[b, :, 7] > 0
        ref = points_in_boxes(coords[rows, 1:4], gt[b, valid, :7]).any(1).long()
        assert torch.equal(fg[rows], ref)
        assert ref.sum() > 0
    loss, _ = w.get_loss()
    with torch.no_grad():
        ref_loss = w.plugin.loss(w.forward_ret_dict["plugin"], fg[None])
    assert torch.isfinite(loss) and torch.allclose(loss, ref_loss)
    # with a margin the shell around each box is ignored
    m = op.foreground_from_gt_boxes(coords, gt, margin=1.0)
    for b in range(2):
        rows = torch.nonzero(coords[:, 0] == b).squeeze(1)
        boxes = gt[b, gt[b, :, 7] > 0, :7]
        inside = points_in_boxes(coords[rows, 1:4], boxes).any(1)
        near = points_in_boxes(coords[rows, 1:4], enlarge_boxes(boxes, 1.0)).any(1)
        assert torch.equal(m[rows], torch.where(inside, 1, torch.where(near, -1, 0)))
    assert (m == -1).any()


def test_no_labels_raise():
    _, points = make_points([200, 200])
    w = make_wrapper()
    with pytest.raises(RuntimeError, match="run forward"):
        w.get_loss()
    with torch.no_grad():
        w(batch(points, 2))
    with pytest.raises(ValueError, match="no foreground labels"):
        w.get_loss()


def test_register_without_pcdet(monkeypatch):
    monkeypatch.setitem(sys.modules, "pcdet", None)   # makes `import pcdet` fail even if installed
    with pytest.raises(ImportError, match="pip install pcdet / OpenPCDet"):
        op.register()
    with pytest.raises(ImportError, match="pip install pcdet"):
        op.PointeNetBackbone({"BASE_NAME": "PointNet2MSG"}, 4)


class FakeHead(nn.Module):
    def __init__(self, labels=None):
        super().__init__()
        self.forward_ret_dict = {"point_cls_labels": labels}

    def forward(self, batch_dict):
        return batch_dict


class FakePointRCNN(nn.Module):
    """Detector3DTemplate's shape: model_cfg, backbone_3d, point_head, get_training_loss() -> 3-tuple."""

    def __init__(self, model_cfg, num_class=3, dataset=None):
        super().__init__()
        self.model_cfg = model_cfg
        self.backbone_3d = op.PointeNetBackbone(model_cfg["BACKBONE_3D"], 4, backbones={"PointNet2MSG": FakeMSG})
        self.point_head = FakeHead()

    def forward(self, batch_dict):
        batch_dict = self.point_head(self.backbone_3d(batch_dict))
        return self.get_training_loss()

    def get_training_loss(self):
        return torch.tensor(2.0), {"point_loss_cls": 0.1}, {}


def snippet_cfg():
    return yaml.safe_load(op.snippet_path().read_text())["MODEL"]


def tiny_cfg(xyz_up=None):
    cfg = snippet_cfg()
    cfg["BACKBONE_3D"]["POINTENET"].update(SIZE="slim", ARGS={"mge": TINY})
    cfg["ROI_HEAD"]["XYZ_UP_LAYER"] = xyz_up or [128, C + 48]
    return cfg


def test_snippet_builds_backbone():
    cfg = snippet_cfg()
    assert cfg["NAME"] == op.DETECTOR_NAME and cfg["BACKBONE_3D"]["NAME"] == op.BACKBONE_NAME
    bb = cfg["BACKBONE_3D"]

    class MSG(FakeMSG):
        def __init__(self, model_cfg, input_channels, **kwargs):
            super().__init__(model_cfg, input_channels, **kwargs)
            self.num_point_features = model_cfg["FP_MLPS"][0][-1]

    m = op.PointeNetBackbone(bb, 4, backbones={"PointNet2MSG": MSG}, grid_size=None, voxel_size=None)
    assert m.plugin.mode == "mge_dse" and m.plugin.size == "kitti" and m.plugin.mge.in_channels == 4
    assert m.num_point_features == 128 + 128 == cfg["ROI_HEAD"]["XYZ_UP_LAYER"][-1]
    assert m.backbone.model_cfg is bb and m.backbone.kwargs == {"grid_size": None, "voxel_size": None}
    assert m.loss_weight == 1.0 and m.label_margin == 0.2
    with pytest.raises(ValueError, match="unknown POINTENET"):
        op.PointeNetBackbone({**bb, "POINTENET": {"MOD": "mge"}}, 4, backbones={"PointNet2MSG": MSG})
    with pytest.raises(ValueError, match="unknown BASE_NAME"):
        op.PointeNetBackbone({**bb, "BASE_NAME": "Nope"}, 4, backbones={"PointNet2MSG": MSG})
    with pytest.raises(ValueError, match="IN_CHANNELS"):
        op.PointeNetBackbone({**bb, "POINTENET": {"IN_CHANNELS": 4}}, 3, backbones={"PointNet2MSG": MSG})


def test_detector_mixin_adds_dse_loss():
    Det = op.add_dse_loss(FakePointRCNN)
    assert Det is op.add_dse_loss(FakePointRCNN) and Det.__name__ == "FakePointRCNNWithDSE"
    assert issubclass(Det, FakePointRCNN) and op.add_dse_loss(Det) is Det
    torch.manual_seed(0)
    det = Det(tiny_cfg()).eval()
    _, points = make_points([256, 256], seed=8)
    labels = cls_labels(512, seed=2)
    det.point_head.forward_ret_dict["point_cls_labels"] = labels
    loss, tb, disp = det(batch(points, 2))
    dse, _ = det.backbone_3d.get_loss(point_head=det.point_head)
    assert det.backbone_3d.label_source == "point_head"
    assert torch.isfinite(loss) and torch.allclose(loss, 2.0 + dse)
    assert tb["point_loss_cls"] == 0.1 and "pointenet_loss" in tb and disp == {}
    with pytest.raises(ValueError, match="XYZ_UP_LAYER"):
        Det(tiny_cfg([128, 128]))
    plain = FakePointRCNN(tiny_cfg())                   # an instance: its class is switched
    assert isinstance(op.add_dse_loss(plain), Det)


def adam_onecycle(model: nn.Module, lr: float = 1e-2) -> torch.optim.Adam:
    """OpenPCDet's ``build_optimizer`` for ``adam_onecycle``, reimplemented: Adam over the trainable
    parameters of the leaf modules (modules without children), in a BN group and a non-BN group."""
    def leaves(m):
        kids = list(m.children())
        return [leaf for k in kids for leaf in leaves(k)] if kids else [m]

    bn = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)
    groups = [[p for m in leaves(model) if isinstance(m, bn) == is_bn for p in m.parameters() if p.requires_grad]
              for is_bn in (False, True)]
    return torch.optim.Adam([{"params": g} for g in groups], lr=lr, betas=(0.9, 0.99))


@pytest.mark.parametrize("mode", ["mge", "mge_dse", "mge_dse_nod"])
def test_adam_onecycle_steps_every_plugin_parameter(mode):
    _, points = make_points([256, 256], seed=9)
    w = make_wrapper(mode).train()
    opt = adam_onecycle(w)
    out = w(batch(points, 2))
    loss = w.get_loss(labels=cls_labels(512, seed=3))[0] + out["point_features"][:, C:].square().mean()
    loss.backward()
    before = {n: p.detach().clone() for n, p in w.named_parameters()}
    opt.step()
    stuck = [n for n, p in w.named_parameters()
             if p.grad is not None and p.grad.abs().max() > 1e-6 and torch.equal(p.detach(), before[n])]
    assert stuck == []
    assert any(n.endswith("aggregate.weights.alpha") for n in before)   # MAA is in the plug-in


def test_wrapper_refuses_parameters_outside_leaf_modules():
    plugin = make_plugin()
    assert op.non_leaf_parameters(plugin) == []
    plugin.mge.register_parameter("gain", nn.Parameter(torch.ones(1)))   # a module with children
    held = {id(p) for g in adam_onecycle(plugin).param_groups for p in g["params"]}
    assert op.non_leaf_parameters(plugin) == ["mge.gain"]
    assert [n for n, p in plugin.named_parameters() if id(p) not in held] == ["mge.gain"]
    with pytest.raises(ValueError, match="adam_onecycle.*never update"):
        op.PointeNetBackboneWrapper(FakeMSG(), plugin)


def test_register_with_fake_pcdet(monkeypatch):
    backbones = types.ModuleType("pcdet.models.backbones_3d")
    backbones.__all__ = {"PointNet2MSG": FakeMSG}
    detectors = types.ModuleType("pcdet.models.detectors")
    detectors.__all__ = {"PointRCNN": FakePointRCNN}
    models = types.ModuleType("pcdet.models")
    models.backbones_3d, models.detectors = backbones, detectors
    pcdet = types.ModuleType("pcdet")
    pcdet.models = models
    for name, mod in [("pcdet", pcdet), ("pcdet.models", models), ("pcdet.models.backbones_3d", backbones),
                      ("pcdet.models.detectors", detectors)]:
        monkeypatch.setitem(sys.modules, name, mod)
    got = op.register()
    assert backbones.__all__["PointeNetBackbone"] is op.PointeNetBackbone
    assert detectors.__all__["PointRCNNWithDSE"] is got["PointRCNNWithDSE"]
    assert issubclass(got["PointRCNNWithDSE"], FakePointRCNN)
    assert op.register() == got                        # idempotent
    m = op.PointeNetBackbone({"BASE_NAME": "PointNet2MSG", "POINTENET": {"SIZE": "slim", "ARGS": {"mge": TINY}}}, 4)
    assert isinstance(m.backbone, FakeMSG)             # BASE_NAME taken from pcdet's registry


def test_convert_state_dict():
    sd = {"backbone_3d.SA_modules.0.w": 1, "backbone_3d.plugin.x": 2, "backbone_3d.backbone.y": 3,
          "point_head.cls.w": 4}
    assert op.convert_state_dict(sd) == {"backbone_3d.backbone.SA_modules.0.w": 1, "backbone_3d.plugin.x": 2,
                                         "backbone_3d.backbone.y": 3, "point_head.cls.w": 4}
    torch.manual_seed(0)
    w = make_wrapper()
    plain = {"backbone_3d." + k: v for k, v in w.backbone.state_dict().items()}
    conv = op.convert_state_dict(plain)
    assert set(conv) <= {"backbone_3d." + k for k in w.state_dict()}


def test_module_imports_without_pcdet():
    code = ("import sys; sys.modules['pcdet'] = None; "
            "import pointenet.integrations.openpcdet as op; print(op.BACKBONE_NAME)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "PointeNetBackbone"


DOC = Path(__file__).resolve().parents[1] / "docs" / "openpcdet.md"


def test_doc_widths_match_the_plugin_and_the_snippet():
    rows = re.findall(r"^\s*\| `(kitti|slim)` \| (`[^|]+`) \| (\d+) \| (\d+) \| `\[128, (\d+)\]`", DOC.read_text(), re.M)
    seen = set()
    for size, modes, plug, width, xyz_up in rows:
        for mode in re.findall(r"`(\w+)`", modes):
            out = PointeNetPlugin(mode=mode, size=size).out_channels
            assert (int(plug), int(width), int(xyz_up)) == (out, 128 + out, 128 + out), (size, mode)
            seen.add((size, mode))
    assert seen == {(s, m) for s in ("kitti", "slim") for m in ("mge", "mge_dse", "mge_dse_nod")}
    assert snippet_cfg()["ROI_HEAD"]["XYZ_UP_LAYER"] == [128, 128 + PointeNetPlugin(size="kitti").out_channels]


def test_doc_versions_match_the_package_metadata():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    meta = tomllib.loads((DOC.parents[1] / "pyproject.toml").read_text())["project"]
    torch_req = next(d for d in meta["dependencies"] if d.startswith("torch"))
    rows = [line for line in DOC.read_text().splitlines() if line.startswith("    | `pointenet` |")]
    assert len(rows) == 1, "docs/openpcdet.md lacks the version table row of pointenet"
    cells = [c.strip() for c in rows[0].split("|")[2:4]]
    assert cells == [meta["requires-python"].replace(">=", ">= "), torch_req[len("torch"):].replace(">=", ">= ")]
