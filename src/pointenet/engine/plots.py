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
    for key in [k for k in rows[0] if k.startswith("val_") or k == "train_acc"]:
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
