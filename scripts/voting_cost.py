"""Cost per shape of test-time voting and ensembles, measured side by side in one run.

    python scripts/voting_cost.py [--model modelnet10] [--checkpoint CKPT] [--votes 10] [--repeats 5]

For batch 1 (``pointenet predict``) and batch 32 (``pointenet eval``) it times, per shape: one pass;
``votes + 1`` views run as one batch (:func:`pointenet.tasks.classification.predict_logits`); the
same views as separate passes; and an ensemble of two copies of the model with batched votes.
Each figure is the median of ``--repeats`` interleaved runs; the ratios to one pass are printed.
"""

from __future__ import annotations

import argparse
import statistics

import torch


def main() -> None:
    from pointenet.benchmarks.runner import interleaved_times
    from pointenet.engine.checkpoint import open_model
    from pointenet.tasks.classification import predict_logits, predict_probabilities, vote_views

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="modelnet10")
    ap.add_argument("--checkpoint")
    ap.add_argument("--votes", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    model, _, name = open_model(args.checkpoint, None if args.checkpoint else args.model)
    kinds = ("scale", "rotate", "resample")
    n, V = model.num_points, args.votes
    print(f"{name}: {n} points, {V} votes ({','.join(kinds)}), torch threads {torch.get_num_threads()}")
    print("| batch | one pass ms/shape | batched votes | separate passes | ensemble of 2, batched votes |")
    print("| --- | --- | --- | --- | --- |")
    for B in (1, 32):
        pts = torch.rand(B, 2 * n, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
        g = torch.Generator().manual_seed(0)
        views = vote_views(pts, n, V, kinds, g)
        cases = {
            "one": lambda: model(pts[:, :n]),
            "batched": lambda: predict_logits(model, pts, V, g, kinds),
            "separate": lambda: [model(views[i * B:(i + 1) * B]) for i in range(V + 1)],
            "ensemble": lambda: predict_probabilities([model, model], pts, V, g, kinds),
        }
        with torch.no_grad():  # interleaved, so that load changes hit every case alike
            times = interleaved_times(cases, args.repeats)
        ms = {k: 1000 * statistics.median(v) / B for k, v in times.items()}
        cells = [f"{ms['one']:.1f}"] + [f"{ms[k]:.1f} ({ms[k] / ms['one']:.1f}x)"
                                         for k in ("batched", "separate", "ensemble")]
        print(f"| {B} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
