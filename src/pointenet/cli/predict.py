"""``pointenet predict (--checkpoint CKPT | --model NAME) FILE... [--json]``: one line per file.

Classification prints the label and its probability; part segmentation (``--category NAME``)
prints the number of points per predicted part and, with ``--save-labels DIR``, writes one part id
per point to ``DIR/<file stem>.seg.txt``. ``--columns`` names the columns of ``.npy`` and headerless
text files (e.g. ``--columns xyz+normals`` for a model that needs normals).
"""

from __future__ import annotations

import json

from .sources import add_model_source, open_models
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("predict", help="classify or segment point cloud files (.pcd .ply .off .npy .txt .xyz)")
    add_model_source(p)
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--category", help="object category of the files (part segmentation)")
    p.add_argument("--save-labels", metavar="DIR", help="write per-point part ids (part segmentation)")
    p.add_argument("--columns", metavar="COLS", help="columns of .npy / headerless text files: xyz (default), "
                   "xyz+normals, xyz+rgb or names such as x,y,z,nx,ny,nz")
    p.add_argument("--voting", type=int, default=0, help="test-time votes per file (classification), "
                   "run as one batch")
    p.add_argument("--vote-kinds", default="scale,rotate,resample", help="what each vote varies, "
                   "comma-separated: scale, rotate (about z, within 15 degrees), resample (another random "
                   "subset of the file's points)")
    p.add_argument("--seed", type=int, default=0, help="seed of the votes")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(run=run)


def _load(path: str, model, keep_all: bool = False, columns: tuple[str, ...] | None = None):
    """``[1, num_points, C]`` float tensor of the file, normalised and resampled for ``model``; with
    ``keep_all`` every point of a file with more (normalised over the points the model sees)."""
    import torch

    import numpy as np

    from ..data.io import read_points
    from ..data.transforms import normalize_unit_sphere, resample

    pts = read_points(path, n_samples=model.num_points, columns=columns)
    need = model.min_points()
    if len(pts) < need:
        raise ValueError(f"{path}: only {len(pts)} points; the model needs at least {need}")
    if "normal" in model.input_features and pts.shape[1] < 6:
        raise ValueError(f"{path}: the model needs normals (x y z nx ny nz) and none were read; a .npy or "
                         "headerless text file names its columns with --columns, e.g. --columns xyz+normals")
    if keep_all and len(pts) > model.num_points:
        first = normalize_unit_sphere(pts[:model.num_points])  # the unvoted view, as without votes
        raw = pts[:model.num_points, :3]
        centre, scale = raw.mean(0), np.linalg.norm(raw - raw.mean(0), axis=1).max()
        rest = pts.astype(np.float32, copy=True)
        rest[:, :3] = (rest[:, :3] - centre) / (scale if scale > 0 else 1.0)
        rest[:model.num_points] = first
        return torch.from_numpy(rest).unsqueeze(0)
    return torch.from_numpy(normalize_unit_sphere(resample(pts, model.num_points))).unsqueeze(0)


def run(args) -> int:
    import torch

    from ..data.io import parse_columns
    from ..tasks.classification import predict_probabilities

    columns = parse_columns(args.columns, "--columns")
    opened = open_models(args)
    model, ckpt, _ = opened[0]
    seg = ckpt.get("task") == "partseg"
    if seg and (len(opened) > 1 or args.voting):
        raise ValueError("ensembles and --voting are for classifiers")
    kinds = tuple(k.strip() for k in args.vote_kinds.split(",") if k.strip())
    if seg:
        if args.category not in ckpt["categories"]:
            raise ValueError(f"part segmentation needs --category, one of: {', '.join(ckpt['categories'])}")
        cat = ckpt["categories"].index(args.category)
    failed = 0
    for path in args.files:
        try:
            x = _load(path, model, keep_all=args.voting > 0 and "resample" in kinds, columns=columns)
        except ValueError as err:
            print(f"pointenet predict: error: {err}", file=sys.stderr)
            failed += 1
            continue
        with torch.no_grad():
            if seg:
                line = _segment(model, x, cat, ckpt, path, args.save_labels)
            else:
                g = torch.Generator().manual_seed(args.seed)
                prob = predict_probabilities([m for m, _, _ in opened], x, args.voting, g, kinds)[0]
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
