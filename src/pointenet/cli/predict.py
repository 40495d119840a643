"""``pointenet predict --checkpoint CKPT FILE... [--json]``: one line per file."""

from __future__ import annotations

import json
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("predict", help="classify point cloud files (.pcd .ply .off .npy .txt .xyz)")
    p.add_argument("--checkpoint", required=True, help="a best.pt / last.pt file")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(run=run)


def run(args) -> int:
    import torch

    from ..data.io import read_points
    from ..data.transforms import normalize_unit_sphere, resample
    from ..engine.checkpoint import load_checkpoint, model_from_checkpoint

    ckpt = load_checkpoint(args.checkpoint)
    if ckpt.get("task") != "classification":
        raise ValueError(f"{args.checkpoint}: predict supports classification checkpoints (got {ckpt.get('task')})")
    model, classes = model_from_checkpoint(ckpt, args.checkpoint), ckpt["classes"]
    failed = 0
    for path in args.files:
        try:
            pts = read_points(path, n_samples=model.num_points)
            if len(pts) < model.min_points():
                raise ValueError(f"{path}: only {len(pts)} points; the model needs at least {model.min_points()}")
            pts = normalize_unit_sphere(resample(pts, model.num_points))
            with torch.no_grad():
                prob = model(torch.from_numpy(pts).unsqueeze(0)).softmax(-1)[0]
        except ValueError as err:
            print(f"pointenet predict: error: {err}", file=sys.stderr)
            failed += 1
            continue
        k = int(prob.argmax())
        if args.json:
            print(json.dumps({"file": str(path), "label": classes[k], "class_id": k, "probability": float(prob[k])}))
        else:
            print(f"{path}\t{classes[k]}\t{float(prob[k]):.4f}")
    return 2 if failed else 0
