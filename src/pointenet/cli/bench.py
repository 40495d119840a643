"""``pointenet bench [--preset NAME] [--points N] [--json]``: speed of the fast models against the
literal reference, measured side by side in one run."""

from __future__ import annotations

import json
import multiprocessing as mp


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="time a preset against the literal reference implementation",
                       epilog="Both models run under the allocator setting of the pointenet command (glibc "
                              "mallopt, see engine.runtime.tune_allocator); POINTENET_NO_MALLOPT=1 times them "
                              "under glibc's default instead. The JSON says which ('allocator').")
    p.add_argument("--preset", default="modelnet40", help="a classification or part-segmentation preset (default modelnet40)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeat", type=int, default=5, help="timed runs per figure (medians are reported)")
    p.add_argument("--points", type=int, default=None, help="also time scene-scale MGE on N points, e.g. 16384")
    p.add_argument("--device", default="cuda" if _cuda() else "cpu")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def _peak_rss(job: str, preset: str, batch: int, points: int | None, device: str, queue) -> None:
    """Run one job in a fresh process and report its peak resident memory (``VmHWM``, KiB)."""
    import torch

    from ..benchmarks import runner
    from ..engine.runtime import tune_allocator

    tune_allocator()
    base = _vm_hwm_kib()
    if job == "scene":
        runner.scene_mge(points, preset, repeat=1, device=device)
    else:
        name, mode = job.split("_")
        model = runner._calibrated(preset, torch.device(device))
        x = runner.sample_inputs(model, batch, torch.Generator().manual_seed(1), device)
        if name == "ref":
            model = runner.reference_from(model)
        if mode == "infer":
            with torch.no_grad():
                model.eval()(*x)
        else:
            runner._train_step(model.train(), x)()
    queue.put((_vm_hwm_kib(), base))


def _vm_hwm_kib() -> int:
    """This process's peak resident set (Linux ``/proc/self/status``; reset by exec, unlike
    ``ru_maxrss``)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return 0


def peak_memory_mib(job: str, preset: str, batch: int, points: int | None, device: str) -> float:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_peak_rss, args=(job, preset, batch, points, device, q))
    p.start()
    p.join(900)
    if p.exitcode != 0:
        p.kill()
        raise RuntimeError(f"peak-memory measurement {job!r} failed (exit code {p.exitcode})")
    peak, _ = q.get(timeout=10)
    return peak / 1024.0


def run(args) -> int:
    from ..benchmarks import runner
    from .info import model_info

    info = model_info(args.preset)
    res = {"params": info["params"], "flops": info["flops"]}
    res.update(runner.compare(args.preset, args.batch, args.repeat, args.device))
    if args.points:
        res.update(runner.scene_mge(args.points, args.preset, device=args.device))
    import sys

    if not args.no_memory and sys.platform.startswith("linux"):
        jobs = ["fast_infer", "ref_infer", "fast_train", "ref_train"] + (["scene"] if args.points else [])
        for job in jobs:
            res[f"{job}_peak_mib"] = peak_memory_mib(job, args.preset, args.batch, args.points, args.device)
    if args.json:
        print(json.dumps(res))
        return 0
    b = args.batch
    print(f"preset {args.preset}: {res['params']:,} parameters, {res['flops'] / 1e9:.2f} GFLOP per shape, "
          f"{res['threads']} threads, {args.device}, {res['allocator']} allocator, {res['cpu']}")
    rows = [("latency b1 (ms)", "latency_b1_ms"), (f"latency b{b} (ms)", f"latency_b{b}_ms"),
            ("throughput (shapes/s)", "throughput"), (f"train step b{b} (ms)", "train_step_ms")]
    print(f"{'':24}{'fast':>12}{'reference':>12}{'ratio':>8}")
    for label, key in rows:
        f, r = res[f"fast_{key}"], res[f"ref_{key}"]
        ratio = f / r if key == "throughput" else r / f
        print(f"{label:24}{f:12.1f}{r:12.1f}{ratio:8.2f}x")
    for mode in ("infer", "train"):
        if f"fast_{mode}_peak_mib" in res:
            print(f"{'peak memory ' + mode + ' (MiB)':24}{res[f'fast_{mode}_peak_mib']:12.0f}"
                  f"{res[f'ref_{mode}_peak_mib']:12.0f}")
    print(f"max relative output difference: {res['max_rel_diff']:.2e}")
    if args.points:
        extra = f", peak {res['scene_peak_mib']:.0f} MiB" if "scene_peak_mib" in res else ""
        print(f"scene MGE, {args.points} points -> {res['centres']} centres: {res['scene_mge_ms']:.0f} ms{extra}")
    return 0
