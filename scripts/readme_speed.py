"""Every speed figure of the README's Speed paragraph, measured again in one run, side by side.

    python scripts/readme_speed.py [--repeat 5] [--runs-b1 20] [--runs-b16 6]
        [--skip-bench] [--skip-export] [--no-memory]

1. What ``pointenet bench --preset P --points 16384`` measures (fast model against the literal
   reference, same weights, interleaved medians), batch 16, for ``modelnet40`` and
   ``shapenetpart``: eval and training-step times and speed-ups, the largest output difference
   relative to the largest output, peak memory of each job in a fresh process (``modelnet40``),
   and scene-scale MGE (16,384 points to 4,096 centres) with its peak memory.
2. ``modelnet40`` exported (``pointenet.cli.export.export``, what ``pointenet export`` runs) to
   ONNX and TorchScript, timed interleaved with the eager model, run by run, at batch 1 and 16:
   min / median of ``--runs-b1`` and ``--runs-b16`` runs after one warm-up. onnxruntime gets as
   many intra-op threads as PyTorch uses, with spinning off (idle threads sleep, so they do not
   take the cores from the runs after them).

Both parts run under the allocator setting of the ``pointenet`` command (``tune_allocator``).
Prints one table: figure, the README's value, this run's value. Needs ``onnx`` and
``onnxruntime`` for part 2 (``pip install 'pointenet[onnx]'``).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import warnings
from pathlib import Path
from typing import Callable

import torch

from pointenet.benchmarks.runner import _calibrated, compare, scene_mge
from pointenet.cli.export import export
from pointenet.engine.runtime import allocator_setting, cpu_description, tune_allocator

# The README's figures (Speed paragraph), as it states them; keep in step with the README.
README_BENCH = {
    "modelnet40": {"infer": "2.4-2.5x", "train": "2.0-2.2x", "fast_latency_b16_ms": "523-544 ms",
                   "ref_latency_b16_ms": "1250-1390 ms", "fast_train_step_ms": "1460-1470 ms",
                   "ref_train_step_ms": "2970-3270 ms", "memory": "about 0.5"},
    "shapenetpart": {"infer": "2.5x", "train": "1.7x"},
}
README_SCENE = {"scene_mge_ms": "about 700 ms", "scene_peak_mib": "320 MiB"}
README_EXPORT_MS = {("onnxruntime", 1): 68, ("onnxruntime", 16): 950, ("eager", 1): 58, ("eager", 16): 670}
README_MAX_REL_DIFF = "1.2e-6"


def interleaved(fns: dict[str, Callable[[], object]], runs: int) -> dict[str, tuple[float, float]]:
    """``{name: (min, median) seconds}`` of ``runs`` interleaved calls of each function."""
    from pointenet.benchmarks.runner import interleaved_times

    return {k: (min(v), statistics.median(v)) for k, v in interleaved_times(fns, runs).items()}


def bench_rows(repeat: int, memory: bool) -> list[tuple[str, str, str]]:
    """Part 1: ``pointenet bench`` for each preset of :data:`README_BENCH` (batch 16), and for
    ``modelnet40`` scene-scale MGE (16,384 points) and, with ``memory``, peak memory of each job
    in a fresh process."""
    from pointenet.cli.bench import peak_memory_mib

    rows = []
    for preset, readme in README_BENCH.items():
        res = compare(preset, batch=16, repeat=repeat)
        rows += [(f"{preset} inference speed-up, batch 16", readme["infer"], f"{res['speedup_infer']:.2f}x"),
                 (f"{preset} training-step speed-up, batch 16", readme["train"], f"{res['speedup_train']:.2f}x"),
                 (f"{preset} max output difference / max output", README_MAX_REL_DIFF, f"{res['max_rel_diff']:.1e}")]
        for key in ("fast_latency_b16_ms", "ref_latency_b16_ms", "fast_train_step_ms", "ref_train_step_ms"):
            rows.append((f"{preset} {key.replace('_', ' ')[:-3]}", readme.get(key, "—"), f"{res[key]:.0f} ms"))
        if memory and "memory" in readme:
            peak = {job: peak_memory_mib(job, preset, 16, None, "cpu") for job in
                    ("fast_infer", "ref_infer", "fast_train", "ref_train")}
            for mode in ("infer", "train"):
                rows.append((f"{preset} peak memory fast / reference, {mode}", readme["memory"],
                             f"{peak[f'fast_{mode}'] / peak[f'ref_{mode}']:.2f} "
                             f"({peak[f'fast_{mode}']:.0f} / {peak[f'ref_{mode}']:.0f} MiB)"))
        print(f"{preset} done", flush=True)
    scene = scene_mge(16384, "modelnet40")
    rows.append(("scene MGE, 16,384 -> 4,096 points", README_SCENE["scene_mge_ms"], f"{scene['scene_mge_ms']:.0f} ms"))
    if memory:
        rows.append(("scene MGE peak memory", README_SCENE["scene_peak_mib"],
                     f"{peak_memory_mib('scene', 'modelnet40', 16, 16384, 'cpu'):.0f} MiB"))
    return rows


def exported_sessions(model: torch.nn.Module, folder: Path) -> dict[str, Callable[[torch.Tensor], object]]:
    """Callables ``points [B, N, 3] -> logits`` for the eager model, its ONNX graph in onnxruntime
    and its TorchScript trace."""
    import onnxruntime as ort

    with warnings.catch_warnings():  # the tracer's notes on loops and indexing
        warnings.simplefilter("ignore")
        onnx_path = export(model, "classification", "onnx", folder / "model.onnx")
        script_path = export(model, "classification", "torchscript", folder / "model.pt")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch.get_num_threads()
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
    scripted = torch.jit.load(str(script_path))
    return {"eager": model, "onnxruntime": lambda x: session.run(None, {"points": x.numpy()})[0],
            "torchscript": scripted}


def export_rows(runs: dict[int, int]) -> list[tuple[str, str, str]]:
    """Part 2: ``modelnet40`` eager, in onnxruntime and as TorchScript, batch 1 and 16."""
    model = _calibrated("modelnet40", torch.device("cpu")).eval()
    rows = []
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        fns = exported_sessions(model, Path(tmp))
        g = torch.Generator().manual_seed(1)
        for batch, n in runs.items():
            x = torch.rand(batch, model.num_points, 3, generator=g)
            eager = model(x)
            for name in ("onnxruntime", "torchscript"):
                diff = float((torch.as_tensor(fns[name](x)) - eager).abs().max() / eager.abs().max())
                print(f"batch {batch}: {name} output difference / max logit {diff:.1e}", flush=True)
            times = interleaved({k: (lambda f=f: f(x)) for k, f in fns.items()}, n)
            for name, (low, mid) in times.items():
                want = README_EXPORT_MS.get((name, batch))
                rows.append((f"modelnet40 {name}, batch {batch}, min / median of {n}",
                             "—" if want is None else f"{want} ms", f"{1000 * low:.0f} / {1000 * mid:.0f} ms"))
            ratio = times["onnxruntime"][0] / times["eager"][0]
            want = README_EXPORT_MS[("onnxruntime", batch)] / README_EXPORT_MS[("eager", batch)]
            rows.append((f"modelnet40 onnxruntime / eager, batch {batch} (mins)", f"{want:.2f}", f"{ratio:.2f}"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per benchmark figure (medians)")
    ap.add_argument("--runs-b1", type=int, default=20, help="timed runs of each exported model at batch 1")
    ap.add_argument("--runs-b16", type=int, default=6, help="timed runs of each exported model at batch 16")
    ap.add_argument("--skip-bench", action="store_true", help="leave out part 1 (fast vs reference)")
    ap.add_argument("--skip-export", action="store_true", help="leave out part 2 (exported models)")
    ap.add_argument("--no-memory", action="store_true", help="leave out the peak-memory subprocesses")
    args = ap.parse_args()
    tune_allocator()
    print(f"{cpu_description()}, {torch.get_num_threads()} threads, allocator {allocator_setting()}", flush=True)
    rows = [] if args.skip_bench else bench_rows(args.repeat, not args.no_memory)
    rows += [] if args.skip_export else export_rows({1: args.runs_b1, 16: args.runs_b16})
    width = max(len(r[0]) for r in rows)
    print(f"\n{'figure':<{width}}  {'README':>10}  this run")
    for figure, readme, now in rows:
        print(f"{figure:<{width}}  {readme:>10}  {now}")


if __name__ == "__main__":
    main()
