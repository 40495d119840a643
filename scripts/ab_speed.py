"""Time this checkout's models against an earlier commit's, side by side in one process.

    python scripts/ab_speed.py --base 2348a27 [--mode eval|train] [--repeat 10] [--preset modelnet40]

The base commit's ``src/pointenet`` is extracted with ``git archive`` into a temporary folder as
package ``pointenet_base`` (the package imports itself relatively), both models get the same
weights, and the two are timed interleaved run by run (batch 16), so that the noise of a shared
machine hits both alike. Prints min and median per version and their ratios.
"""

from __future__ import annotations

import argparse
import io
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import torch

from pointenet.benchmarks.runner import _calibrated, _train_step, sample_inputs
from pointenet.engine.runtime import tune_allocator


def _base_package(rev: str, root: Path) -> Path:
    tar = subprocess.run(["git", "archive", rev, "src/pointenet"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(root, filter="data")
    (root / "src" / "pointenet").rename(root / "pointenet_base")
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="git revision to compare against")
    ap.add_argument("--mode", choices=("eval", "train"), default="eval")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--preset", default="modelnet40")
    args = ap.parse_args()
    tune_allocator()
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, str(_base_package(args.base, Path(tmp))))
        import pointenet_base.models as base_models

        new = _calibrated(args.preset, torch.device("cpu"))
        old = base_models.create_model(preset=args.preset)
        old.load_state_dict(new.state_dict())
        x = sample_inputs(new, 16, torch.Generator().manual_seed(1))
        if args.mode == "eval":
            new.eval(), old.eval()
            torch.set_grad_enabled(False)
            print(f"max abs output difference: {float((new(*x) - old(*x)).abs().max()):.2e}")
            fns = {"this": lambda: new(*x), "base": lambda: old(*x)}
        else:
            new.train(), old.train()
            fns = {"this": _train_step(new, x), "base": _train_step(old, x)}
        for fn in fns.values():
            fn()
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.repeat):
            for k, fn in fns.items():
                start = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - start)
    for k, v in times.items():
        print(f"{k}: min {1000 * min(v):.0f} ms, median {1000 * statistics.median(v):.0f} ms")
    print(f"base / this: min {min(times['base']) / min(times['this']):.2f}x, "
          f"median {statistics.median(times['base']) / statistics.median(times['this']):.2f}x")


if __name__ == "__main__":
    main()
