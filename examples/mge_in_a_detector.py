"""Tutorial: plug PointeNet's MGE features into a point-based detector's per-point features.

At scene level, PointeNet is not a detector of its own: its Multivariate Geometric Encoding
(MGE) adds per-point geometric features (spatial neighbours, pseudo-normals and
pseudo-curvatures, aggregated by MAA) to whatever per-point features an existing point-based
detector computes, before its heads (the paper's eq. 2 concatenates them, and DSE's semantic
features, with the detector's). The pattern, independent of the detector:

1. run ``pointenet.nn.MGE`` on the scene's points: a list of levels ``(xyz_i, feat_i)`` at
   fewer and fewer points (FPS centres);
2. carry each level's features back to every input point with
   ``pointenet.ops.three_nn_interpolate`` (inverse-distance weights of the 3 nearest centres);
3. concatenate them with the detector's own per-point features, ``[B, N, C_det + C_mge]``.

``MGEPlugin`` below does 1-2 and can wrap any detector. The detector here is a toy one (a
shared per-point MLP, a foreground-segmentation head and a box-centre head, as in the first
stage of PointRCNN), trained for a few steps on generated scenes of boxes standing on a ground
plane, once without and once with the plug-in, so that the two can be compared. Run::

    python examples/mge_in_a_detector.py            # a few minutes on 2 cores
    python examples/mge_in_a_detector.py --tiny     # well under a minute: what the tests run

The last line printed is ``result: {...}`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import torch
from torch import nn

from pointenet.nn import MGE
from pointenet.ops import three_nn_interpolate


class MGEPlugin(nn.Module):
    """Per-point MGE features for a detector: ``(xyz [B, N, 3], feats [B, N, C]) -> [B, N, out_dim]``.

    MGE runs on the whole scene; the features of each of its levels (after the first, which is
    only the embedded input) are interpolated back to the N input points and concatenated.
    ``scale`` divides the coordinates fed to MGE as input features (metres to roughly unit
    range); the geometry itself (FPS, kNN, offsets, normals, curvatures) uses the raw ``xyz``.
    Channel counts must be multiples of 6 (PosE encodes 3 coordinates with sines and cosines).
    """

    def __init__(self, in_channels: int = 3, embed_dim: int = 12, k: int = 16,
                 reducers=(4, 4), dim_expansion=(2, 2), blocks=(1, 1), surface_neighbours=(16, 8),
                 scale: float = 10.0):
        super().__init__()
        self.mge = MGE(in_channels, embed_dim, k, list(reducers), list(dim_expansion), list(blocks),
                       list(surface_neighbours), aggregation="maa", maa_tail="linear")
        self.scale = scale
        self.out_dim = sum(self.mge.dims[1:])

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        levels = self.mge(xyz, feats / self.scale)
        return torch.cat([three_nn_interpolate(xyz, lxyz, lfeat) for lxyz, lfeat in levels[1:]], -1)


class ToyPointDetector(nn.Module):
    """Stand-in for a point-based detector's first stage: a per-point MLP on the coordinates
    (the detector's own features), optionally widened by a plug-in, then a foreground logit and
    a regression of the offset from each point to the centre of its box."""

    def __init__(self, plugin: nn.Module | None = None, width: int = 64):
        super().__init__()
        self.backbone = nn.Sequential(nn.Linear(3, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.plugin = plugin
        d = width + (plugin.out_dim if plugin is not None else 0)
        self.seg_head = nn.Sequential(nn.Linear(d, width), nn.ReLU(), nn.Linear(width, 1))
        self.box_head = nn.Sequential(nn.Linear(d, width), nn.ReLU(), nn.Linear(width, 3))

    def point_features(self, xyz: torch.Tensor) -> torch.Tensor:
        f = self.backbone(xyz / 10.0)
        if self.plugin is not None:          # the one-line change to a detector
            f = torch.cat([f, self.plugin(xyz, xyz)], -1)
        return f

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.point_features(xyz)
        return self.seg_head(f).squeeze(-1), self.box_head(f)


def make_scene(n_points: int, gen: torch.Generator, n_boxes: int = 4, extent: float = 20.0):
    """A toy LiDAR-like scene: points on a ground plane and on the surfaces of ``n_boxes`` boxes
    (car-sized, random yaw). Returns ``xyz [N, 3]``, foreground labels ``[N]`` and, per point,
    the offset to the centre of its box (zero for ground points) ``[N, 3]``."""
    n_fg = n_points // 3
    sizes = torch.tensor([4.0, 1.8, 1.5]) * (0.8 + 0.4 * torch.rand(n_boxes, 3, generator=gen))
    centres = (torch.rand(n_boxes, 2, generator=gen) - 0.5) * extent
    yaws = torch.rand(n_boxes, generator=gen) * math.pi
    which = torch.randint(0, n_boxes, (n_fg,), generator=gen)
    # a point on a box surface: a random point in the box pushed to a random face
    u = torch.rand(n_fg, 3, generator=gen) - 0.5
    axis = torch.randint(0, 3, (n_fg,), generator=gen)
    u[torch.arange(n_fg), axis] = torch.where(torch.rand(n_fg, generator=gen) < 0.5, -0.5, 0.5)
    local = u * sizes[which]
    c, s = torch.cos(yaws[which]), torch.sin(yaws[which])
    x = c * local[:, 0] - s * local[:, 1] + centres[which, 0]
    y = s * local[:, 0] + c * local[:, 1] + centres[which, 1]
    z = local[:, 2] + sizes[which, 2] / 2
    fg = torch.stack([x, y, z], -1)
    box_centre = torch.stack([centres[which, 0], centres[which, 1], sizes[which, 2] / 2], -1)
    ground = torch.cat([(torch.rand(n_points - n_fg, 2, generator=gen) - 0.5) * extent * 1.2,
                        0.05 * torch.randn(n_points - n_fg, 1, generator=gen)], -1)
    xyz = torch.cat([fg, ground]) + 0.02 * torch.randn(n_points, 3, generator=gen)
    labels = torch.cat([torch.ones(n_fg), torch.zeros(n_points - n_fg)])
    offsets = torch.cat([box_centre - fg, torch.zeros(n_points - n_fg, 3)])
    perm = torch.randperm(n_points, generator=gen)
    return xyz[perm], labels[perm], offsets[perm]


def batch_of_scenes(batch: int, n_points: int, gen: torch.Generator):
    scenes = [make_scene(n_points, gen) for _ in range(batch)]
    return tuple(torch.stack(t) for t in zip(*scenes))


def loss_fn(model, xyz, labels, offsets):
    logit, offset = model(xyz)
    # foreground is a third of the points: weight it twice, so that both classes count alike
    seg = nn.functional.binary_cross_entropy_with_logits(logit, labels, pos_weight=torch.tensor(2.0))
    fg = labels > 0
    reg = nn.functional.smooth_l1_loss(offset[fg], offsets[fg]) if fg.any() else offset.sum() * 0
    return seg + reg, logit, offset


def train_and_score(model, steps: int, batch: int, n_points: int, seed: int) -> dict:
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    # a decaying learning rate lets the weights settle, so that the batch-norm running statistics
    # (what eval mode uses) catch up with them by the end of a short run
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    losses, start = [], time.time()
    model.train()
    for _ in range(steps):
        loss, _, _ = loss_fn(model, *batch_of_scenes(batch, n_points, gen))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    model.eval()
    with torch.no_grad():  # held-out scenes from another stream
        xyz, labels, offsets = batch_of_scenes(batch, n_points, torch.Generator().manual_seed(seed + 1000))
        loss, logit, offset = loss_fn(model, xyz, labels, offsets)
        pred, fg = logit > 0, labels > 0
        iou = float((pred & fg).sum() / (pred | fg).sum().clamp(min=1))
        centre_err = float((offset[fg] - offsets[fg]).norm(dim=-1).mean())
    head = max(1, len(losses) // 5)
    return {"params": sum(p.numel() for p in model.parameters()), "train_loss_first": sum(losses[:head]) / head,
            "train_loss_last": sum(losses[-head:]) / head, "heldout_loss": float(loss),
            "foreground_iou": iou, "centre_error_m": centre_err, "seconds": round(time.time() - start, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=None, help="points per scene")
    parser.add_argument("--steps", type=int, default=None, help="training steps per model")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--tiny", action="store_true", help="small scenes and few steps, for CI")
    args = parser.parse_args(argv)
    n_points = args.points or (512 if args.tiny else 2048)
    steps = args.steps or (100 if args.tiny else 300)

    torch.manual_seed(0)
    plugin = MGEPlugin()
    xyz, _, _ = batch_of_scenes(2, n_points, torch.Generator().manual_seed(0))
    with torch.no_grad():
        extra = plugin.eval()(xyz, xyz)
    print(f"MGE plug-in: {sum(p.numel() for p in plugin.parameters()):,} parameters; levels of "
          f"{[d for d in plugin.mge.dims[1:]]} channels at {[n_points // 4, n_points // 16]} centres; "
          f"per-point features {list(extra.shape)} for scenes {list(xyz.shape)}")

    results = {}
    for name, plug in (("detector alone", None), ("detector + MGE", MGEPlugin())):
        torch.manual_seed(0)
        res = train_and_score(ToyPointDetector(plug), steps, args.batch, n_points, seed=1)
        results[name] = res
        print(f"{name:>15}: {res['params']:>7,} parameters, train loss {res['train_loss_first']:.3f} -> "
              f"{res['train_loss_last']:.3f}, held-out foreground IoU {res['foreground_iou']:.3f}, "
              f"centre error {res['centre_error_m']:.2f} m ({res['seconds']} s)")
    print("result: " + json.dumps({"points": n_points, "steps": steps, "plugin_features": list(extra.shape),
                                   "plugin_out_dim": plugin.out_dim, **results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
