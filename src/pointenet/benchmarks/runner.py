"""Side-by-side timing of the fast models against the literal reference, in one process.

Every figure is the median of ``repeat`` runs, fast and reference interleaved run by run, so that
a noisy shared machine slows both alike; speed-ups are ratios of those medians.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable

import torch

from ..engine.runtime import allocator_setting, cpu_description
from ..models import create_model
from .reference import perturb_, reference_from


def interleaved_times(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, list[float]]:
    """Seconds of ``repeat`` calls of each function, one of each in turn (so that load changes hit
    every function alike), after one warm-up call each; CUDA is synchronised after each call."""
    for fn in fns.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            start = time.perf_counter()
            fn()
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            times[k].append(time.perf_counter() - start)
    return times


def _median_times(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    return {k: statistics.median(v) for k, v in interleaved_times(fns, repeat).items()}


def sample_inputs(model: torch.nn.Module, batch: int, generator: torch.Generator,
                  device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
    """Random inputs for ``model``: points ``[batch, N, 3]`` in the unit cube (``[batch, N, 6]``
    with unit normals when the model reads them), and category ids ``[batch]`` for a part
    segmenter."""
    n = model.num_points
    points = torch.rand(batch, n, 3, generator=generator)
    if "normal" in model.input_features:
        normals = torch.nn.functional.normalize(torch.randn(batch, n, 3, generator=generator), dim=-1)
        points = torch.cat([points, normals], -1)
    if hasattr(model, "num_categories"):
        return points.to(device), torch.randint(0, model.num_categories, (batch,), generator=generator).to(device)
    return (points.to(device),)


def _calibrated(preset: str, device: torch.device) -> torch.nn.Module:
    """The preset's model with batch-norm statistics from a few train-mode passes, then every
    parameter and statistic perturbed (:func:`~.reference.perturb_`), so that the output
    comparison covers each of them (at initial values MAA's eq. 7 is a plain sum and batch
    norm's affine the identity)."""
    torch.manual_seed(0)
    model = create_model(preset=preset).to(device)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(2):
            model(*sample_inputs(model, 8, g, device))
    return perturb_(model, seed=0)


def _train_step(model: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> Callable[[], None]:
    """One SGD step on ``inputs`` (cross-entropy against class 0 of every output row)."""
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)

    def step():
        opt.zero_grad(set_to_none=True)
        logits = model(*inputs)
        logits = logits.reshape(-1, logits.shape[-1])
        target = torch.zeros(logits.shape[0], dtype=torch.long, device=logits.device)
        torch.nn.functional.cross_entropy(logits, target).backward()
        opt.step()
    return step


def compare(preset: str = "modelnet40", batch: int = 16, repeat: int = 5,
            device: str = "cpu") -> dict[str, Any]:
    """Latency (batch 1 and ``batch``), throughput, training-step time and output difference of
    the fast model and the literal reference with the same (perturbed, :func:`_calibrated`)
    weights (a classification or part-segmentation preset)."""
    dev = torch.device(device)
    fast = _calibrated(preset, dev).eval()
    ref = reference_from(fast).to(dev).eval()
    g = torch.Generator().manual_seed(1)
    x1, xb = sample_inputs(fast, 1, g, dev), sample_inputs(fast, batch, g, dev)
    with torch.no_grad():
        a, b = fast(*xb), ref(*xb)
        max_rel = float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))

        def infer(m, x):
            return lambda: m(*x)
        t1 = _median_times({"fast": infer(fast, x1), "ref": infer(ref, x1)}, repeat)
        tb = _median_times({"fast": infer(fast, xb), "ref": infer(ref, xb)}, repeat)
    fast.train()
    ref.train()
    tt = _median_times({"fast": _train_step(fast, xb), "ref": _train_step(ref, xb)}, max(3, repeat // 2))
    out: dict[str, Any] = {"preset": preset, "device": str(dev), "batch": batch, "repeat": repeat,
                           "threads": torch.get_num_threads(), "allocator": allocator_setting(),
                           "cpu": cpu_description(),
                           "max_rel_diff": max_rel}
    for name in ("fast", "ref"):
        out[f"{name}_latency_b1_ms"] = 1000 * t1[name]
        out[f"{name}_latency_b{batch}_ms"] = 1000 * tb[name]
        out[f"{name}_throughput"] = batch / tb[name]
        out[f"{name}_train_step_ms"] = 1000 * tt[name]
    out["speedup_infer_b1"] = t1["ref"] / t1["fast"]
    out["speedup_infer"] = tb["ref"] / tb["fast"]
    out["speedup_train"] = tt["ref"] / tt["fast"]
    return out


def scene_mge(points: int = 16384, preset: str = "modelnet40", repeat: int = 3,
              device: str = "cpu") -> dict[str, Any]:
    """Eval-mode MGE of the preset's encoder settings over one LiDAR-sized cloud, first stage
    sampling ``points / 4`` centres (16,384 -> 4,096)."""
    from ..models.registry import load_preset
    from ..nn import MGE

    spec = load_preset(preset)["model"]
    stage = {k: spec[k] for k in ("alpha", "beta", "aggregation", "maa_tail", "surface_embedding", "offset_norm")
             if k in spec}
    torch.manual_seed(0)
    enc = MGE(3, spec["embed_dim"], spec["k"], [4, 2, 2, 2], spec["dim_expansion"], spec["blocks"],
              spec["surface_neighbours"], **stage).to(device).eval()
    g = torch.Generator().manual_seed(2)
    xyz = (torch.rand(1, points, 3, generator=g) * torch.tensor([70.0, 80.0, 4.0])).to(device)
    with torch.no_grad():
        t = _median_times({"mge": lambda: enc(xyz, xyz)}, repeat)["mge"]
        levels = enc(xyz, xyz)
    return {"points": points, "centres": levels[1][0].shape[1], "scene_mge_ms": 1000 * t,
            "feature_shape": list(levels[-1][1].shape)}
