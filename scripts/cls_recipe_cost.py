"""Training cost of the ModelNet10 recipe candidates, measured side by side in one run.

    OMP_NUM_THREADS=1 python scripts/cls_recipe_cost.py [--steps 10] [--batch 32] [--shapes 3592]

Candidates: the preset ``modelnet10`` at 512 and 1,024 points, and the paper's ModelNet40 encoder
(preset ``modelnet40``: embedding 36, k 40, surface neighbours 40 / 12, residual MAA tail) with a
10-class head at 512 and 1,024 points. A step is one SGD step on a random batch
(:func:`pointenet.benchmarks.runner.sample_inputs`: forward, cross-entropy, backward, update); the
candidates are interleaved step by step (:func:`~pointenet.benchmarks.runner.interleaved_times`)
so that load changes on a shared machine hit all of them alike. Prints the median seconds per step,
the ratio to ``modelnet10`` at 512 points, and what an epoch over ``--shapes`` training shapes and
a 25-epoch schedule cost at that rate (training steps only: no data loading, no validation pass).
"""

from __future__ import annotations

import argparse
import statistics

import torch

#: Candidate name -> (preset, overrides of its model arguments).
CANDIDATES = {
    "`modelnet10`, 512 points": ("modelnet10", {}),
    "`modelnet10`, 1,024 points": ("modelnet10", {"num_points": 1024}),
    "`modelnet40` encoder (10-class head), 512 points": ("modelnet40", {"num_classes": 10, "num_points": 512}),
    "`modelnet40` encoder (10-class head), 1,024 points": ("modelnet40", {"num_classes": 10}),
}


def measure(steps: int, batch: int) -> dict[str, dict]:
    """Per candidate: trainable parameters and the seconds of each of ``steps`` interleaved
    training steps at ``batch`` shapes."""
    from pointenet.benchmarks.runner import _train_step, interleaved_times, sample_inputs
    from pointenet.models import create_model

    fns, params = {}, {}
    for name, (preset, overrides) in CANDIDATES.items():
        torch.manual_seed(0)
        model = create_model(preset=preset, **overrides).train()
        inputs = sample_inputs(model, batch, torch.Generator().manual_seed(0))
        fns[name] = _train_step(model, inputs)
        params[name] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    times = interleaved_times(fns, steps)
    return {k: {"params": params[k], "step_s": times[k]} for k in fns}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10, help="timed steps per candidate (after one warm-up)")
    ap.add_argument("--batch", type=int, default=32, help="shapes per step (the presets' batch size)")
    ap.add_argument("--shapes", type=int, default=3592, help="training shapes per epoch (90 %% of ModelNet10's)")
    args = ap.parse_args()
    rows = measure(args.steps, args.batch)
    steps_per_epoch = args.shapes // args.batch
    base = statistics.median(next(iter(rows.values()))["step_s"])
    print(f"Median of {args.steps} interleaved training steps, batch {args.batch}, "
          f"torch threads {torch.get_num_threads()}; an epoch = {steps_per_epoch} steps.\n")
    print("| candidate | params | s / step | × `modelnet10` 512 | s / epoch | 25 epochs |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, r in rows.items():
        s = statistics.median(r["step_s"])
        print(f"| {name} | {r['params']:,} | {s:.3f} | {s / base:.2f} | {s * steps_per_epoch:,.0f} | "
              f"{s * steps_per_epoch * 25 / 60:.0f} min |")


if __name__ == "__main__":
    main()
