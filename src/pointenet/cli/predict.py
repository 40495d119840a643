"""``pointenet predict (--checkpoint CKPT | --model NAME) FILE... [--json]``: one line per file.

Classification prints the label and its probability; part segmentation (``--category NAME``)
prints the number of points per predicted part and, with ``--save-labels DIR``, writes one part id
per point to ``DIR/<file stem>.seg.txt``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("predict", help="classify or segment point cloud files (.pcd .ply .off .npy .txt .xyz)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a best.pt / last.pt file")
    src.add_argument("--model", help="a shipped model, e.g. modelnet10")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--category", help="object category of the files (part segmentation)")
    p.add_argument("--save-labels", metavar="DIR", help="write per-point part ids (part segmentation)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(run=run)


def _load(path: str, model):
    """``[1, num_points, C]`` float tensor of the file, normalised and resampled for ``model``."""
    import torch

    from ..data.io import read_points
    from ..data.transforms import normalize_unit_sphere, resample

    pts = read_points(path, n_samples=model.num_points)
    need = model.min_points()
    if len(pts) < need:
        raise ValueError(f"{path}: only {len(pts)} points; the model needs at least {need}")
    if "normal" in model.input_features and pts.shape[1] < 6:
        raise ValueError(f"{path}: the model needs normals (x y z nx ny nz), the file has only xyz")
    return torch.from_numpy(normalize_unit_sphere(resample(pts, model.num_points))).unsqueeze(0)


def run(args) -> int:
    import torch

    from ..engine.checkpoint import open_model

    model, ckpt, _ = open_model(args.checkpoint, args.model)
    seg = ckpt.get("task") == "partseg"
    if seg:
        if args.category not in ckpt["categories"]:
            raise ValueError(f"part segmentation needs --category, one of: {', '.join(ckpt['categories'])}")
        cat = ckpt["categories"].index(args.category)
    failed = 0
    for path in args.files:
        try:
            x = _load(path, model)
        except ValueError as err:
            print(f"pointenet predict: error: {err}", file=sys.stderr)
            failed += 1
            continue
        with torch.no_grad():
            if seg:
                line = _segment(model, x, cat, ckpt, path, args.save_labels)
            else:
                prob = model(x).softmax(-1)[0]
                k = int(prob.argmax())
                line = {"file": str(path), "label": ckpt["classes"][k], "class_id": k, "probability": float(prob[k])}
        if args.json:
            print(json.dumps(line))
        elif seg:
            print(f"{path}\t{args.category}\t" + " ".join(f"{p}:{n}" for p, n in line["parts"].items()))
        else:
            print(f"{path}\t{line['label']}\t{line['probability']:.4f}")
    return 2 if failed else 0


def _segment(model, x, cat: int, ckpt, path: str, save_dir: str | None) -> dict:
    import torch

    from ..metrics.segmentation import restrict_to_category

    category = torch.tensor([cat])
    pred = restrict_to_category(model(x, category), category, ckpt["parts_of_category"])[0]
    ids, counts = pred.unique(return_counts=True)
    line = {"file": str(path), "category": ckpt["categories"][cat],
            "parts": {int(i): int(n) for i, n in zip(ids, counts)}}
    if save_dir:
        out = Path(save_dir) / (Path(path).stem + ".seg.txt")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("\n".join(str(int(p)) for p in pred) + "\n")
        line["labels"] = str(out)
    return line
