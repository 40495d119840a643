"""Rebuild a run folder's small files from a checkpoint that holds the run's history, e.g. a
shipped model (``pointenet/weights/*.pt`` are the ``best.pt`` of their runs):

    python scripts/run_from_checkpoint.py CKPT OUT [--wall SECONDS] [--cache DIR]

writes ``OUT/config.yaml`` (the checkpoint's configuration), ``OUT/log.csv`` (its per-epoch
history, the columns ``pointenet train`` writes), ``OUT/metrics.json`` (the best epoch's
validation figures from the checkpoint, and the test split evaluated anew with the checkpoint's
weights, as ``pointenet train`` does at the end of a run) and, with ``--wall``, ``OUT/wall.txt``
(the run's seconds, which the checkpoint does not hold). Only the checkpoint of a run's last
epoch holds the whole run: one of an earlier epoch is refused. (A ``best.pt`` written by an
earlier version of the trainer lacks its own epoch's row: ``log.csv`` then ends one epoch early,
which the script says on stderr; the validation figures of that epoch are in ``metrics.json``.)
The test split is rebuilt from the configuration (simulated frames: from the frame cache,
``--cache`` or the configuration's, or simulated again: the same frames either way). Refuses an
``OUT`` that already holds a run. One CPU thread by default (``--threads``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def rebuild(ckpt_path: str | Path, out: str | Path, wall: int | None = None,
            cache: str | None = None) -> dict:
    """Write the files of the module docstring into ``out``; returns the metrics."""
    import yaml

    from pointenet.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from pointenet.engine.sections import TrainSection
    from pointenet.engine.trainer import (eval_options, existing_run, log_fields, run_metrics,
                                          write_log)
    from pointenet.tasks import task_for

    out = Path(out)
    if existing_run(out):
        raise SystemExit(f"{out} already holds a run ({', '.join(existing_run(out))})")
    ckpt = load_checkpoint(ckpt_path)
    for key in ("config", "history", "best", "epoch"):
        if key not in ckpt:
            raise SystemExit(f"{ckpt_path} has no '{key}': not the checkpoint of a training run")
    cfg, history = ckpt["config"], ckpt["history"]
    epoch = int(ckpt["epoch"])
    if epoch != int(cfg["train"]["epochs"]) or len(history) not in (epoch, epoch - 1):
        raise SystemExit(f"{ckpt_path} holds epoch {epoch} and {len(history)} history rows of a "
                         f"{cfg['train']['epochs']}-epoch run: only the checkpoint of a run's last epoch "
                         "holds the whole run")
    if len(history) < epoch:
        print(f"{ckpt_path}: the history lacks the checkpoint's own epoch ({epoch}; a best.pt written "
              "before its epoch's row was added): log.csv has the epochs before it", file=sys.stderr)
    run_cfg = cfg if cache is None else {**cfg, "data": {**cfg["data"], "cache": cache}}
    _, task = task_for(cfg["model"]["name"])
    fields = log_fields(task)
    model = model_from_checkpoint(ckpt, ckpt_path)
    options = eval_options(TrainSection.from_dict(cfg["train"]), final=True)
    metrics = run_metrics(run_cfg, model, ckpt["best"], epoch, options)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    write_log(out / "log.csv", fields, history)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if wall is not None:
        (out / "wall.txt").write_text(f"{int(wall)}\n")
    return metrics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="a checkpoint with the run's config and history")
    ap.add_argument("out", help="the run folder to write")
    ap.add_argument("--wall", type=int, help="the run's seconds, written to OUT/wall.txt")
    ap.add_argument("--cache", help="the simulated frames' cache (default: the configuration's)")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    metrics = rebuild(args.checkpoint, args.out, args.wall, args.cache)
    print(json.dumps({k: v for k, v in metrics.items() if k.startswith("test_")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
