"""``pointenet train [--config FILE | --preset NAME] [--data SPEC] [key=value ...] --out DIR``.

An ``--out`` that already holds a run is refused unless ``--resume`` continues it or
``--overwrite`` replaces it."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..engine.config import DEFAULT_PRESET, load_config
from ..engine.distributed import shutdown_distributed


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a model (default: the embedded synthetic job)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", help="experiment YAML file")
    src.add_argument("--preset", help=f"shipped preset (default: {DEFAULT_PRESET})")
    p.add_argument("--data", help="data set spec: synthetic, folder:/path")
    p.add_argument("--out", help="output folder (default: runs/<preset>)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", nargs="?", const="", metavar="CKPT",
                       help="resume from CKPT (default: OUT/last.pt)")
    again.add_argument("--overwrite", action="store_true",
                       help="train into an --out that already holds a run, deleting its run files first")
    p.add_argument("--json", action="store_true", help="print the final metrics as one JSON line")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. train.epochs=5")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..engine.trainer import Trainer

    cfg = load_config(args.preset, args.config, args.overrides)
    if args.data:
        cfg.setdefault("data", {})["spec"] = args.data
    out = Path(args.out or Path("runs") / (args.preset or (Path(args.config).stem if args.config else DEFAULT_PRESET)))
    _check_out(out, resume=args.resume is not None, overwrite=args.overwrite)
    trainer = Trainer(cfg, out, progress=not args.no_progress)
    if args.resume is not None:
        trainer.resume(args.resume or out / "last.pt")
    metrics = trainer.fit()
    shutdown_distributed(trainer.dist)
    if not trainer.dist.is_main:  # torchrun: rank 0 reports
        return 0
    if args.json:
        print(json.dumps(metrics))
    else:
        print(summary_line(metrics, trainer.task.LOG_METRICS) + f"; outputs in {out}")
    return 0


def _check_out(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse an ``out`` that holds a run unless it is resumed or overwritten on purpose; with
    ``overwrite``, delete its run files (on the main rank only, under torchrun)."""
    from ..engine.trainer import clear_run, existing_run

    found = existing_run(out)
    if not found or resume:
        return
    if not overwrite:
        raise ValueError(f"{out} already holds a run ({', '.join(found)}); continue it with --resume, "
                         f"replace it with --overwrite, or choose another --out")
    if int(os.environ.get("RANK", "0")) == 0:
        clear_run(out)


def summary_line(metrics: dict, names) -> str:
    """``done: best val OA 0.9800 (epoch 23), test OA ...`` for whatever the task logs."""
    show = lambda split: ", ".join(f"{split} {m} {metrics[f'{split}_{m}']:.4f}" for m in names  # noqa: E731
                                   if metrics.get(f"{split}_{m}") is not None)
    line = f"done: best epoch {metrics['best_epoch']}: {show('val') or 'no validation split'}"
    return line + (f"; {show('test')}" if any(f"test_{m}" in metrics for m in names) else "")
