"""Figures: training curves from ``log.csv``, confusion matrices, part-segmentation renders.

Needs the optional ``matplotlib`` (``pip install 'pointenet[plot]'``); imported lazily.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ImportError("plots need matplotlib: pip install 'pointenet[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def training_curves(log_csv: str | Path, out_png: str | Path) -> Path:
    """Loss and every validation metric of ``log.csv`` against the epoch, as one PNG."""
    plt = _pyplot()
    with open(log_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{log_csv} has no epochs to plot")
    epochs = [int(r["epoch"]) for r in rows]
    fig, (ax_loss, ax_metric) = plt.subplots(1, 2, figsize=(10, 4))
    ax_loss.plot(epochs, [float(r["train_loss"]) for r in rows], label="train loss")
    ax_loss.set_xlabel("epoch")
    ax_loss.legend()
    for key in [k for k in rows[0] if (k.startswith("val_") or k == "train_acc") and rows[0][k]]:
        ax_metric.plot(epochs, [float(r[key]) for r in rows], label=key)
    ax_metric.set_xlabel("epoch")
    ax_metric.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return Path(out_png)


def confusion_png(cm, classes: list[str], out_png: str | Path) -> Path:
    """Row-normalised confusion matrix ``cm [C, C]`` (rows: true class) as a PNG."""
    plt = _pyplot()
    cm = np.asarray(cm, dtype=float)
    norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    size = max(4.0, 0.35 * len(classes))
    fig, ax = plt.subplots(figsize=(size + 1, size))
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(classes)), classes, rotation=90)
    ax.set_yticks(range(len(classes)), classes)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return Path(out_png)


def parts_png(points, truth, pred, out_png: str | Path, title: str = "") -> Path:
    """Ground truth beside prediction for one shape: ``points [N, 3+]``, part ids ``[N]``."""
    plt = _pyplot()
    pts = np.asarray(points)[:, :3]
    fig = plt.figure(figsize=(9, 4.5))
    for i, (labels, name) in enumerate(((truth, "ground truth"), (pred, "prediction"))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.scatter(pts[:, 0], pts[:, 2], pts[:, 1], c=np.asarray(labels), cmap="tab10", s=2)
        ax.set_title(f"{title} {name}".strip())
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return Path(out_png)


def bev_png(path: str | Path, points, gt_boxes=None, pred_boxes=None, title: str | None = None,
            limits: tuple[float, float, float, float] | None = None) -> Path:
    """Bird's-eye view of a LiDAR scene as a PNG.

    ``points [N, 3+]`` (LiDAR frame: x forward, y left), coloured by height z; ``gt_boxes [M, 7]``
    drawn in green and ``pred_boxes [K, 7]`` (or ``[K, 5]`` BEV boxes) in red, each with a tick
    from the centre to the front face. Arrays may be numpy or torch. ``limits = (xmin, xmax, ymin,
    ymax)`` in metres; default: the points' extent.
    """
    import torch

    from ..ops.boxes import bev_corners

    plt = _pyplot()
    pts = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    pts = pts.reshape(-1, pts.shape[-1] if pts.ndim else 3)[:, :3].astype(np.float64)
    fig, ax = plt.subplots(figsize=(10, 10))
    if len(pts):
        lo, hi = np.percentile(pts[:, 2], [1, 99])
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=0.3, cmap="viridis", vmin=lo, vmax=max(hi, lo + 1e-3),
                        linewidths=0, rasterized=True)
        fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.02, label="z (m)")
    for boxes, colour, label in ((gt_boxes, "tab:green", "ground truth"), (pred_boxes, "tab:red", "prediction")):
        if boxes is None:
            continue
        b = torch.as_tensor(boxes.detach().cpu() if isinstance(boxes, torch.Tensor) else np.asarray(boxes),
                            dtype=torch.float64)
        b = b.reshape(-1, b.shape[-1]) if b.numel() else b.reshape(0, 7)
        corners = bev_corners(b).numpy()                       # [M, 4, 2], corners 0, 1 = front face
        for i, c in enumerate(corners):
            ring = np.vstack([c, c[:1]])
            ax.plot(ring[:, 0], ring[:, 1], color=colour, linewidth=1.2, label=label if i == 0 else None)
            front = (c[0] + c[1]) / 2
            centre = c.mean(0)
            ax.plot([centre[0], front[0]], [centre[1], front[1]], color=colour, linewidth=1.2)
    if limits is not None:
        ax.set_xlim(limits[0], limits[1])
        ax.set_ylim(limits[2], limits[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    if title:
        ax.set_title(title)
    if gt_boxes is not None or pred_boxes is not None:
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
