"""Seconds per training frame and per evaluation frame of every det-sim* detection preset, measured
in one process on one thread, the presets interleaved (``pointenet.benchmarks.runner.
interleaved_times``: round r times every preset once, so that load changes on a shared machine hit
all of them alike).

    OMP_NUM_THREADS=1 python scripts/det_frame_cost.py [--steps N] [--presets P ...] [--json FILE]
        [--points N] [--batch B] [--frames F] [--cache DIR] [--set key=value ...]

A training step is what ``pointenet detect train`` does per batch (``Trainer._epoch``): the task's
loss (scene augmentation, forward with the targets), backward, gradient clipping when the preset
sets it, the optimizer step of the preset (AdamW, its lr and weight decay). The batches are the
data pipeline's simulated frames (``data.train_size = F``, default two batches; the frames come
from / go to the frame cache, ``--cache``, default the preset's) at the preset's batch size and
points per frame, not the detector's ``example_inputs`` (one car per frame: its proposals, targets
and NMS are not those of a KITTI-like scene). An evaluation step is the forward in eval mode under
``no_grad`` on the same batches (proposals, refinement, NMS; the KITTI AP computation of a
validation pass is not included). Every figure is the median over ``--steps`` rounds after one
warm-up round, divided by the batch size.

Prints a markdown table: preset, trainable parameters, seconds per training frame, seconds per
evaluation frame, and both as a ratio to ``det-sim`` (the first preset when det-sim is not
measured) and to the preset's own detector alone (``det-sim-ssd`` for point-ssd presets,
``det-sim`` for PointRCNN ones). Evaluation runs at the weights after the timed training steps,
near initial: a trained detector keeps a different number of boxes through NMS. Use
``--steps 1 --points 1024`` for a smoke check (seconds); a figure to report wants ``--steps 20`` or
more at the presets' own points.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

#: Model name -> the preset of that detector alone.
FAMILY_BASE = {"point-ssd": "det-sim-ssd", "pointrcnn": "det-sim"}


#: Table 7 row order of the plug-in variants (the preset name after ``det-sim`` / ``det-sim-ssd``).
_ROWS = ("", "-mge", "-mge-dse-nod", "-mge-dse-nod-noalpha", "-mge-dse", "-mge-dse-learned")


def _row_key(name: str) -> tuple:
    family = "det-sim-ssd" if name.startswith("det-sim-ssd") else "det-sim"
    tail = name[len(family):]
    return (family == "det-sim-ssd", _ROWS.index(tail) if tail in _ROWS else len(_ROWS), name)


def det_sim_presets() -> list[str]:
    """Every det-sim*.yaml preset of the configs folder: the PointRCNN ones, then point-ssd, each in
    Table 7's row order."""
    import pointenet

    root = Path(pointenet.__file__).resolve().parent / "configs"
    return sorted((p.stem for p in root.glob("det-sim*.yaml")), key=_row_key)


def _configs(presets, points, batch, frames, cache, overrides):
    from pointenet.engine.config import load_config

    cfgs = {}
    for p in presets:
        extra = list(overrides)
        if points:
            extra += [f"data.num_points={points}", f"model.num_points={points}"]
        if batch:
            extra.append(f"train.batch_size={batch}")
        cfg = load_config(p, overrides=extra)
        bs = int(cfg["train"]["batch_size"])
        n = frames or 2 * bs
        if n < bs:
            raise SystemExit(f"--frames {n} is less than one batch ({bs}) of {p}")
        cfg["data"]["train_size"] = n
        if cache is not None:
            cfg["data"]["cache"] = None if cache.lower() in ("", "none", "null") else cache
        cfgs[p] = cfg
    return cfgs


def build(presets, points=None, batch=None, frames=None, cache=None, overrides=()):
    """Per preset: the model, its training step and evaluation step (closures over batches of
    simulated frames), its batch size and parameter count."""
    import torch

    from pointenet.data.build import points_per_cloud
    from pointenet.engine.sections import TrainSection
    from pointenet.engine.trainer import build_split, make_optimizer
    from pointenet.models import create_model
    from pointenet.tasks import detection as T

    cfgs = _configs(presets, points, batch, frames, cache, overrides)
    datasets: dict[str, list] = {}  # one set of batches per distinct data section (and batch size)
    out = {}
    for p, cfg in cfgs.items():
        t = TrainSection.from_dict(cfg["train"])
        bs = int(t.batch_size)
        key = json.dumps([cfg["data"], bs, t.seed], sort_keys=True, default=str)
        if key not in datasets:
            ds = build_split(cfg, "train")
            datasets[key] = (ds, [T.collate([ds[i] for i in range(j, j + bs)])
                                  for j in range(0, len(ds) - bs + 1, bs)])
        ds, batches = datasets[key]
        torch.manual_seed(0)
        spec = dict(cfg["model"], **T.model_args(ds), num_points=points_per_cloud(cfg))
        model = create_model(**spec)
        opt = make_optimizer(model.parameters(), t)
        options = t.options()
        gen = torch.Generator().manual_seed(int(t.seed))
        clip = t.grad_clip
        state = {"train": 0, "eval": 0}

        def train_step(model=model, opt=opt, options=options, gen=gen, clip=clip, batches=batches, state=state):
            batch = batches[state["train"] % len(batches)]
            state["train"] += 1
            model.train()
            loss, _, _ = T.training_loss(model, batch, options, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
            opt.step()

        def eval_step(model=model, batches=batches, state=state):
            batch = batches[state["eval"] % len(batches)]
            state["eval"] += 1
            model.eval()
            with torch.no_grad():
                model(batch["points"])

        out[p] = {"model": model, "train": train_step, "eval": eval_step, "batch": bs,
                  "points": points_per_cloud(cfg), "name": cfg["model"]["name"],
                  "params": sum(x.numel() for x in model.parameters() if x.requires_grad)}
    return out


def measure(presets, steps: int = 5, **kwargs) -> dict:
    """Median seconds per training / evaluation frame of each preset (``steps`` interleaved rounds
    after one warm-up round each) and the ratios, as a dict (what ``--json`` writes)."""
    import torch

    from pointenet.benchmarks.runner import interleaved_times
    from pointenet.engine.runtime import cpu_description

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass
    start = time.perf_counter()
    built = build(presets, **kwargs)
    train = interleaved_times({p: b["train"] for p, b in built.items()}, steps)
    evals = interleaved_times({p: b["eval"] for p, b in built.items()}, steps)
    rows = []
    for p, b in built.items():
        rows.append({"preset": p, "model": b["name"], "params": b["params"], "batch": b["batch"], "points": b["points"],
                     "train_s_per_frame": statistics.median(train[p]) / b["batch"],
                     "eval_s_per_frame": statistics.median(evals[p]) / b["batch"],
                     "train_step_s": train[p], "eval_step_s": evals[p]})
    by = {r["preset"]: r for r in rows}
    ref = "det-sim" if "det-sim" in by else rows[0]["preset"]
    for r in rows:
        base = FAMILY_BASE.get(r["model"])
        for k in ("train", "eval"):
            r[f"{k}_ratio"] = r[f"{k}_s_per_frame"] / by[ref][f"{k}_s_per_frame"]
            r[f"{k}_ratio_alone"] = (r[f"{k}_s_per_frame"] / by[base][f"{k}_s_per_frame"]) if base in by else None
        r["alone"] = base if base in by else None
    return {"steps": steps, "threads": torch.get_num_threads(), "torch": torch.__version__,
            "cpu": cpu_description(), "reference": ref, "seconds": time.perf_counter() - start, "rows": rows}


def markdown(res: dict) -> str:
    ref = res["reference"]
    lines = [f"Seconds per frame, median of {res['steps']} interleaved rounds after a warm-up, "
             f"{res['threads']} thread, {res['cpu']}, torch {res['torch']}; training: loss + backward + "
             f"optimizer step, evaluation: eval-mode forward (no AP computation).\n",
             f"| preset | params | batch × points | s / training frame | s / eval frame | train × `{ref}` "
             f"| eval × `{ref}` | train × alone | eval × alone |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    fmt = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
    for r in res["rows"]:
        lines.append(f"| `{r['preset']}` | {r['params']:,} | {r['batch']} × {r['points']} | "
                     f"{r['train_s_per_frame']:.3f} | {r['eval_s_per_frame']:.3f} | {r['train_ratio']:.2f} | "
                     f"{r['eval_ratio']:.2f} | {fmt(r['train_ratio_alone'])} | {fmt(r['eval_ratio_alone'])} |")
    lines.append(f"\n× alone: against the preset's detector alone (`det-sim-ssd` / `det-sim`). "
                 f"Measured in {res['seconds']:.0f} s.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=10, help="timed rounds per preset (default 10; 1 for a smoke check)")
    ap.add_argument("--presets", nargs="+", help="presets to time (default: every det-sim*.yaml)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures (every step's seconds too) as JSON")
    ap.add_argument("--points", type=int, help="points per frame (default: each preset's data.num_points)")
    ap.add_argument("--batch", type=int, help="frames per batch (default: each preset's train.batch_size)")
    ap.add_argument("--frames", type=int, help="simulated frames the batches cycle over (default: two batches)")
    ap.add_argument("--cache", help="frame cache folder, or 'none' (default: each preset's data.cache)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="config overrides applied to every preset, e.g. data.sampling=random")
    args = ap.parse_args(argv)
    if args.steps < 1:
        ap.error("--steps must be at least 1")
    presets = args.presets or det_sim_presets()
    res = measure(presets, args.steps, points=args.points, batch=args.batch, frames=args.frames, cache=args.cache,
                  overrides=args.overrides)
    print(markdown(res), end="")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
