"""Draws docs/figures/architecture.png, the PointeNet diagram used by the README and the docs.

Run: ``python docs/figures/architecture.py`` (needs matplotlib).
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

BLUE, GREEN, ORANGE, GREY, PURPLE = "#cfe2f3", "#d9ead3", "#fce5cd", "#eeeeee", "#e4d7f5"


def box(ax, x, y, w, h, text, color, size=9):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.08",
                                fc=color, ec="#444444", lw=1))
    ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=size)


def arrow(ax, a, b, style="-|>"):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle=style, mutation_scale=12, lw=1, color="#444444"))


def main(out: Path) -> None:
    fig, ax = plt.subplots(figsize=(12, 5.2))
    ax.set_xlim(0, 12)
    ax.set_ylim(0, 5.2)
    ax.axis("off")
    box(ax, 0.1, 3.3, 1.3, 0.9, "points\n[B, N, 3]", GREY)
    box(ax, 1.8, 3.3, 1.3, 0.9, "PosE / linear\nembedding", GREY)
    # one MGE stage, drawn open
    ax.add_patch(FancyBboxPatch((3.4, 1.9), 5.4, 3.1, boxstyle="round,pad=0.02,rounding_size=0.1",
                                fc="white", ec="#888888", ls="--", lw=1))
    ax.text(6.1, 4.85, "MGE stage (x 4): FPS -> kNN -> MLGA", ha="center", fontsize=10, weight="bold")
    box(ax, 3.6, 3.5, 1.2, 0.7, "FPS\nN -> N/2", BLUE)
    box(ax, 3.6, 2.3, 1.2, 0.7, "kNN\n(k)", BLUE)
    box(ax, 5.2, 3.8, 1.9, 0.6, "spatial: (L[f_j, f_c] + PosE(dp))\n x PosE(dp)   (eq. 4)", GREEN, 7.5)
    box(ax, 5.2, 3.0, 1.9, 0.6, "normal N_c  (eq. 5)\ncovariance -> eigvec", GREEN, 7.5)
    box(ax, 5.2, 2.2, 1.9, 0.6, "curvature C_c  (eq. 6)\nnormalised eigvals", GREEN, 7.5)
    box(ax, 7.4, 2.8, 1.2, 1.0, "MAA\nsum a_i f_i + b_i\n(eq. 7)", ORANGE, 8)
    for y in (4.1, 3.3, 2.5):
        arrow(ax, (7.1, y), (7.4, 3.3))
    arrow(ax, (4.8, 3.85), (5.2, 4.1))
    arrow(ax, (4.8, 2.65), (5.2, 3.3))
    arrow(ax, (4.8, 2.65), (5.2, 2.5))
    arrow(ax, (4.2, 3.5), (4.2, 3.0))
    arrow(ax, (1.4, 3.75), (1.8, 3.75))
    arrow(ax, (3.1, 3.75), (3.6, 3.85))
    box(ax, 9.1, 3.9, 1.3, 0.7, "max + mean\npool", GREY)
    box(ax, 10.6, 3.9, 1.3, 0.7, "classifier\n[B, classes]", PURPLE)
    box(ax, 9.1, 2.9, 2.8, 0.7, "feature propagation (3-NN)\nper-point parts [B, N, P]", PURPLE, 8)
    arrow(ax, (8.6, 3.4), (9.1, 4.2))
    arrow(ax, (8.6, 3.3), (9.1, 3.25))
    arrow(ax, (10.4, 4.25), (10.6, 4.25))
    # scene level
    ax.text(0.1, 1.45, "scene level (detection plug-in)", fontsize=10, weight="bold")
    box(ax, 0.1, 0.3, 1.9, 0.9, "LiDAR frame\n16,384 x (x, y, z, r)", GREY, 8)
    box(ax, 2.4, 0.3, 1.9, 0.9, "scene MGE + FP\nf^g per point", GREEN, 8)
    box(ax, 4.7, 0.3, 2.4, 0.9, "DSE: 4 FC + sigmoid -> p, f^s\n2 FC + softmax(|x|,|y|) -> d", ORANGE, 8)
    box(ax, 7.5, 0.3, 1.9, 0.9, "loss (eq. 8)\n-d (1-p_t)^(1/d) log p_t", ORANGE, 8)
    box(ax, 9.8, 0.3, 2.1, 0.9, "concat(f^g, f^s) ->\nPointRCNN features", PURPLE, 8)
    arrow(ax, (2.0, 0.75), (2.4, 0.75))
    arrow(ax, (4.3, 0.75), (4.7, 0.75))
    arrow(ax, (7.1, 0.75), (7.5, 0.75))
    arrow(ax, (9.4, 0.75), (9.8, 0.75))
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main(Path(__file__).with_suffix(".png"))
