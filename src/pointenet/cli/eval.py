"""``pointenet eval --checkpoint CKPT [--data SPEC] [--split test] [--json]``."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint on a data split")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a best.pt / last.pt file")
    src.add_argument("--model", help="a shipped model, e.g. modelnet10")
    p.add_argument("--data", help="data set spec (default: the one the model was trained on)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--voting", type=int, default=None, help="test-time voting rounds (default: config)")
    p.add_argument("--protocol", choices=["pointnet2", "release"], default=None,
                   help="part mIoU protocol (segmentation; default: config)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    from torch.utils.data import DataLoader

    from ..engine.checkpoint import open_model
    from ..engine.trainer import build_split
    from ..tasks import TASKS

    model, ckpt, name = open_model(args.checkpoint, args.model)
    cfg, task_name = ckpt["config"], ckpt.get("task")
    if task_name not in TASKS:
        raise ValueError(f"{name}: unknown task {task_name!r}")
    task = TASKS[task_name]
    ds = build_split(cfg, args.split, args.data)
    _check_labels(model, ds, task_name)
    t = cfg["train"]
    opts = {"voting": int(t.get("voting", 0)) if args.voting is None else args.voting,
            "protocol": args.protocol or t.get("miou_protocol", "pointnet2"), "seed": int(t.get("seed", 0))}
    res = task.evaluate(model, DataLoader(ds, batch_size=args.batch_size), ds, **opts)
    out = {"split": args.split, "samples": len(ds), **{m: res[m] for m in task.LOG_METRICS}}
    out.update({"voting": opts["voting"]} if task_name == "classification" else {"protocol": opts["protocol"]})
    if args.json:
        print(json.dumps(out))
    else:
        shown = "  ".join(f"{m} {res[m]:.4f}" for m in task.LOG_METRICS)
        print(f"{args.split}: {shown}  ({len(ds)} shapes)")
    return 0


def _check_labels(model, ds, task_name: str) -> None:
    if task_name == "classification" and ds.num_classes != model.num_classes:
        raise ValueError(f"the data set has {ds.num_classes} classes but the model was trained on {model.num_classes}")
    if task_name == "partseg" and ds.num_parts != model.num_parts:
        raise ValueError(f"the data set has {ds.num_parts} parts but the model was trained on {model.num_parts}")
