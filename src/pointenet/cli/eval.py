"""``pointenet eval --checkpoint CKPT [--data SPEC] [--split test] [--json]``."""

from __future__ import annotations

import json

from .sources import add_model_source, open_models


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint on a data split")
    add_model_source(p)
    p.add_argument("--data", help="data set spec (default: the one the model was trained on)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--voting", type=int, default=None, help="test-time voting rounds (default: config)")
    p.add_argument("--vote-kinds", default="scale", help="what each vote varies, comma-separated: scale "
                   "(the authors' anisotropic scaling), rotate (about z, within 15 degrees), resample (another "
                   "random subset of the points read; use with --points) (classification)")
    p.add_argument("--points", type=int, default=None, help="points read per shape (default: the model's); "
                   "more than the model takes gives resample votes and perturbations points to draw from")
    p.add_argument("--perturb", default=None, help="validation protocol: shift each shape first, "
                   "comma-separated kinds of resample, density, scale, rotate, jitter (classification)")
    p.add_argument("--protocol", choices=["pointnet2", "release"], default=None,
                   help="part mIoU protocol (segmentation; default: config)")
    p.add_argument("--seed", type=int, default=None, help="seed of votes and perturbations (default: config)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--per-class", action="store_true", help="also print per-class accuracy / per-category mIoU")
    p.add_argument("--plots", metavar="DIR", help="write confusion.png (classification) or part renders "
                   "(segmentation) into DIR; needs matplotlib")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    from torch.utils.data import DataLoader

    from ..data.build import build_split
    from ..tasks import TASKS

    opened = open_models(args)
    model, ckpt, name = opened[0]
    cfg, task_name = ckpt["config"], ckpt.get("task")
    if task_name not in TASKS:
        raise ValueError(f"{name}: unknown task {task_name!r}")
    task = TASKS[task_name]
    if args.points is not None:
        cfg = dict(cfg, data=dict(cfg["data"], num_points=args.points))
    ds = build_split(cfg, args.split, args.data)
    for other, _, _ in opened:
        _check_labels(other, ds, task_name)
    t = cfg["train"]
    opts = {"voting": int(t.get("voting", 0)) if args.voting is None else args.voting,
            "protocol": args.protocol or t.get("miou_protocol", "pointnet2"), "seed": int(t.get("seed", 0)) if args.seed is None else args.seed}
    if task_name == "classification":
        opts["vote_kinds"] = _kinds(args.vote_kinds)
        opts["perturb"] = _kinds(args.perturb or "")
        model = [m for m, _, _ in opened] if len(opened) > 1 else model
    elif len(opened) > 1 or args.perturb:
        raise ValueError("ensembles and --perturb are for classification checkpoints")
    res = task.evaluate(model, DataLoader(ds, batch_size=args.batch_size), ds, **opts)
    out = {"split": args.split, "samples": len(ds), **{m: res[m] for m in task.LOG_METRICS}}
    if args.per_class:
        out["per_class"] = _per_class(res, ds, task_name)
    if args.plots:
        out["plots"] = _plots(args.plots, model, ds, res, task_name)
    if task_name == "classification":
        out.update(voting=opts["voting"], vote_kinds=list(opts["vote_kinds"]), perturb=list(opts["perturb"]),
                   points=ds[0]["points"].shape[0], models=len(opened))
    else:
        out["protocol"] = opts["protocol"]
    if args.json:
        print(json.dumps(out))
    else:
        shown = "  ".join(f"{m} {res[m]:.4f}" for m in task.LOG_METRICS)
        print(f"{args.split}: {shown}  ({len(ds)} shapes)")
        for name, value in out.get("per_class", {}).items():
            print(f"  {name:>16}: " + ("n/a" if value is None else f"{value:.4f}"))
        for path in out.get("plots", []):
            print(f"wrote {path}")
    return 0


def _kinds(text: str) -> tuple[str, ...]:
    return tuple(k.strip() for k in text.split(",") if k.strip())


def _per_class(res: dict, ds, task_name: str) -> dict:
    if task_name == "partseg":
        return dict(res["per_category"])
    from ..metrics import per_class_accuracy

    return dict(zip(ds.classes, per_class_accuracy(res["confusion"])))


def _plots(folder: str, model, ds, res: dict, task_name: str) -> list[str]:
    from pathlib import Path

    import torch

    from ..engine import plots
    from ..metrics.segmentation import restrict_to_category

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    if task_name == "classification":
        return [str(plots.confusion_png(res["confusion"], list(ds.classes), out / "confusion.png"))]
    paths = []
    for i in range(min(4, len(ds))):
        item = ds[i]
        cat = item["category"].view(1)
        with torch.no_grad():
            pred = restrict_to_category(model(item["points"][None], cat), cat, ds.parts_of_category)[0]
        name = ds.categories[int(cat)]
        paths.append(str(plots.parts_png(item["points"], item["seg"], pred, out / f"parts_{i}_{name}.png", name)))
    return paths


def _check_labels(model, ds, task_name: str) -> None:
    if task_name == "classification" and ds.num_classes != model.num_classes:
        raise ValueError(f"the data set has {ds.num_classes} classes but the model was trained on {model.num_classes}")
    if task_name == "partseg" and ds.num_parts != model.num_parts:
        raise ValueError(f"the data set has {ds.num_parts} parts but the model was trained on {model.num_parts}")
