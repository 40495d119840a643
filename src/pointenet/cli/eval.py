"""``pointenet eval --checkpoint CKPT [--data SPEC] [--split test] [--json]``."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint on a data split")
    p.add_argument("--checkpoint", required=True, help="a best.pt / last.pt file")
    p.add_argument("--data", help="data set spec (default: the one the model was trained on)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--voting", type=int, default=None, help="test-time voting rounds (default: config)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    from torch.utils.data import DataLoader

    from ..data.spec import build_dataset
    from ..engine.checkpoint import load_checkpoint, model_from_checkpoint
    from ..tasks.classification import evaluate

    ckpt = load_checkpoint(args.checkpoint)
    if ckpt.get("task") != "classification":
        raise ValueError(f"{args.checkpoint}: eval supports classification checkpoints (got {ckpt.get('task')})")
    model = model_from_checkpoint(ckpt, args.checkpoint)
    cfg = ckpt["config"]
    d, t = cfg["data"], cfg["train"]
    ds = build_dataset(args.data or d["spec"], args.split, model.num_points, seed=int(t.get("seed", 0)),
                       **{k: v for k, v in d.items() if k.endswith("_size")})
    if ds.num_classes != model.num_classes:
        raise ValueError(f"the data set has {ds.num_classes} classes but the model was trained on {model.num_classes}")
    voting = int(t.get("voting", 0)) if args.voting is None else args.voting
    res = evaluate(model, DataLoader(ds, batch_size=args.batch_size), model.num_classes, voting=voting)
    out = {"split": args.split, "samples": len(ds), "oa": res["oa"], "macc": res["macc"], "voting": voting}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.split}: OA {res['oa']:.4f}  mAcc {res['macc']:.4f}  ({len(ds)} shapes, voting {voting})")
    return 0
