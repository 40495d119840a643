"""The ModelNet10 validation protocol: a classifier scored on its validation split clean and under
the shifts a test split can differ by (another sampling of the surface, uneven density, scale,
small rotations about the up axis, noise), each shifted score averaged over seeds.

    python scripts/validation_protocol.py --data folder:ROOT/modelnet10 --model modelnet10 \
        --checkpoint runs/a/best.pt [--voting 10 --vote-kinds scale,rotate,resample] [--json]

Prints one row per classifier (OA, with mAcc in the JSON): ``clean`` (the model's points, first rows as
stored), one column per perturbation, and ``shifted``: the mean over seeds of the combined shift
``resample,scale,rotate,jitter`` and of ``density,scale,rotate,jitter``; ``shifted`` is the figure
recipes are chosen by. Shapes are read with 1,024 points so that resampling has points to draw from.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.data import DataLoader

SINGLE = ("resample", "density", "scale", "rotate", "jitter")
COMBINED = (("resample", "scale", "rotate", "jitter"), ("density", "scale", "rotate", "jitter"))


def score(model, data: str, cfg: dict, perturb=(), seed: int = 0, voting: int = 0, kinds=("scale",),
          points: int = 1024) -> dict:
    from pointenet.data.build import build_split
    from pointenet.tasks.classification import evaluate

    cfg = dict(cfg, data=dict(cfg["data"], num_points=points))
    ds = build_split(cfg, "val", data)
    res = evaluate(model, DataLoader(ds, batch_size=32), ds, voting=voting, seed=seed,
                   vote_kinds=kinds, perturb=perturb)
    return {"oa": res["oa"], "macc": res["macc"]}


def protocol(model, data: str, cfg: dict, seeds: int = 3, voting: int = 0, kinds=("scale",),
             single: bool = True) -> dict:
    """All figures of one classifier (or ensemble: a list of models); ``single=False`` leaves out
    the one-perturbation columns (clean and shifted only)."""
    start = time.perf_counter()
    points = int(cfg["model"].get("num_points", 512))
    row = {"clean": score(model, data, cfg, voting=voting, kinds=kinds, points=points)}
    for p in SINGLE if single else ():
        row[p] = score(model, data, cfg, (p,), 0, voting, kinds)
    shifted = [score(model, data, cfg, c, s, voting, kinds) for c in COMBINED for s in range(seeds)]
    row["shifted"] = {m: sum(r[m] for r in shifted) / len(shifted) for m in ("oa", "macc")}
    row["shifted_std"] = {m: float(torch.tensor([r[m] for r in shifted]).std()) for m in ("oa", "macc")}
    row["seconds"] = time.perf_counter() - start
    return row


def main() -> None:
    from pointenet.engine.checkpoint import open_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="e.g. folder:ROOT/modelnet10")
    ap.add_argument("--model", action="append", default=[], help="a shipped model (repeatable)")
    ap.add_argument("--checkpoint", action="append", default=[], help="a checkpoint (repeatable)")
    ap.add_argument("--ensemble", action="store_true", help="also score the ensemble of all given")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--voting", type=int, default=0)
    ap.add_argument("--vote-kinds", default="scale")
    ap.add_argument("--shifted-only", action="store_true", help="clean and shifted columns only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    kinds, single = tuple(args.vote_kinds.split(",")), not args.shifted_only
    opened = [open_model(None, m) for m in args.model] + [open_model(c, None) for c in args.checkpoint]
    rows = {name: protocol(m, args.data, ckpt["config"], args.seeds, args.voting, kinds, single)
            for m, ckpt, name in opened}
    if args.ensemble and len(opened) > 1:
        rows["ensemble"] = protocol([m for m, _, _ in opened], args.data, opened[0][1]["config"],
                                    args.seeds, args.voting, kinds, single)
    if args.json:
        print(json.dumps(rows))
        return
    cols = ["clean", *(SINGLE if single else ()), "shifted"]
    print("| classifier | " + " | ".join(cols) + " | seconds |")
    print("| --- |" + " --- |" * (len(cols) + 1))
    for name, row in rows.items():
        cells = [f"{row[c]['oa']:.3f}" for c in cols]
        cells[-1] += f" ± {row['shifted_std']['oa']:.3f}"
        print(f"| {name} | " + " | ".join(cells) + f" | {row['seconds']:.0f} |")


if __name__ == "__main__":
    main()
