"""Tutorial: global shape descriptors from a trained PointeNet, and nearest-neighbour retrieval.

A PointeNet classifier ends with ``max + mean`` pooling over the points of its last MGE level,
then an MLP head. The pooled vector, ``model.features(points) -> [B, D]``, is a compact shape
descriptor: shapes of the same kind lie close together, even for classes the model never saw.
This script

1. loads a model: the shipped ``modelnet10`` classifier (``--model``) or your ``--checkpoint``,
2. encodes a gallery of shapes: files from a ``ROOT/<class>/<split>/<file>`` tree
   (``--root``, e.g. ModelNet10 as files), or generated shapes when no root is given,
3. encodes each query on its own (a batch of one, as a search service would) and ranks the
   gallery by cosine similarity (of descriptors centred on the gallery mean),
4. prints the top matches and the retrieval precision (the share of the top ``k`` matches,
   the query itself left out, that have the query's class).

Run::

    python examples/feature_retrieval.py                        # generated shapes, shipped model
    python examples/feature_retrieval.py --root /data/ModelNet10 --split test --per-class 20
    python examples/feature_retrieval.py --checkpoint runs/mine/best.pt --root /data/mine
    python examples/feature_retrieval.py --tiny                 # a few seconds: what the tests run

The last line printed is ``result: {...}`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from pointenet.data.folder import FolderDataset
from pointenet.data.synthetic import make_sample
from pointenet.data.transforms import normalize_unit_sphere, resample
from pointenet.engine.checkpoint import open_model

GENERATED_CLASSES = ("sphere", "cube", "cylinder", "cone", "torus", "table")


def gallery_from_folder(root: str, split: str, per_class: int, num_points: int):
    """``(points [M, num_points, C], labels [M], class names, item names)`` from a folder tree."""
    ds = FolderDataset(root, split=split, num_points=num_points)
    picked, seen = [], {}
    for i, (_, label) in enumerate(ds.items):
        if seen.get(label, 0) < per_class:
            seen[label] = seen.get(label, 0) + 1
            picked.append(i)
    points = torch.stack([ds[i]["points"] for i in picked])
    labels = np.array([ds.items[i][1] for i in picked])
    return points, labels, ds.classes, [ds.items[i][0].name for i in picked]


def gallery_generated(per_class: int, num_points: int):
    """The same, from the procedural shapes of ``pointenet.data.synthetic`` (randomly rotated,
    scaled, partly occluded and noisy; a stand-in for your own files)."""
    pts, labels = [], []
    for i in range(per_class * len(GENERATED_CLASSES)):
        p, label = make_sample(i, "test", num_points, seed=3, classes=GENERATED_CLASSES)
        pts.append(normalize_unit_sphere(resample(p, num_points)))
        labels.append(label)
    names = [f"{GENERATED_CLASSES[c]}_{i:03d}" for i, c in enumerate(labels)]
    return torch.from_numpy(np.stack(pts)), np.array(labels), list(GENERATED_CLASSES), names


@torch.no_grad()
def encode(model, points: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """Raw descriptors ``[M, D]``, ``batch`` clouds at a time."""
    return torch.cat([model.features(points[i:i + batch]) for i in range(0, len(points), batch)])


def normalise(feats: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Centred on the gallery mean, then L2-normalised, so that a dot product is the cosine
    similarity. (The pooled features are mostly positive; without centring every pair of
    shapes has a cosine close to 1 and the ranking is less sharp.)"""
    return torch.nn.functional.normalize(feats - mean, dim=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--model", default=None, help="a shipped model (default: modelnet10)")
    src.add_argument("--checkpoint", help="a best.pt written by pointenet train")
    parser.add_argument("--root", help="a ROOT/<class>/<split>/<file> tree (default: generated shapes)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--per-class", type=int, default=None, help="gallery shapes per class")
    parser.add_argument("--top", type=int, default=5, help="matches shown and scored per query")
    parser.add_argument("--queries", type=int, default=None, help="number of queries (spread over the classes)")
    parser.add_argument("--no-centre", action="store_true", help="plain cosine of the raw descriptors")
    parser.add_argument("--tiny", action="store_true", help="a small gallery, for CI")
    args = parser.parse_args(argv)

    model, ckpt, name = open_model(args.checkpoint, None if args.checkpoint else (args.model or "modelnet10"))
    torch.set_grad_enabled(False)
    n = model.num_points
    per_class = args.per_class or (4 if args.tiny else 20)
    if args.root:
        points, labels, classes, items = gallery_from_folder(args.root, args.split, per_class, n)
    else:
        points, labels, classes, items = gallery_generated(per_class, n)
    raw = encode(model, points)
    mean = raw.mean(0) if not args.no_centre else torch.zeros(raw.shape[1])
    gallery = normalise(raw, mean)
    print(f"model {name}: {sum(p.numel() for p in model.parameters()):,} parameters, descriptor of "
          f"{gallery.shape[1]} channels; gallery of {len(points)} shapes in {len(classes)} classes")

    n_queries = min(len(points), args.queries or (len(classes) if args.tiny else 4 * len(classes)))
    query_ids = np.linspace(0, len(points) - 1, n_queries).round().astype(int)
    k = min(args.top, len(points) - 1)
    self_first, precision = 0, []
    for q in query_ids:
        f = normalise(encode(model, points[q:q + 1]), mean)   # the query on its own
        sims = (gallery @ f[0]).numpy()
        order = np.argsort(-sims, kind="stable")
        self_first += int(order[0] == q)
        others = [i for i in order if i != q][:k]
        precision.append(float(np.mean(labels[others] == labels[q])))
        shown = ", ".join(f"{items[i]} ({sims[i]:.3f})" for i in order[:k + 1])
        print(f"query {items[q]} [{classes[labels[q]]}]: {shown}")
    result = {"model": name, "gallery": len(points), "queries": int(n_queries), "top": k,
              "self_retrieved_first": self_first / n_queries,
              f"precision_at_{k}": float(np.mean(precision)),
              "chance_precision": float(np.mean([(np.sum(labels == labels[q]) - 1) / (len(labels) - 1)
                                                  for q in query_ids]))}
    print(f"the query itself came first for {self_first}/{n_queries} queries; "
          f"precision@{k} {result[f'precision_at_{k}']:.3f} (chance {result['chance_precision']:.3f})")
    print("result: " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
