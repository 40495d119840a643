"""``pointenet info PRESET [--json]``: parameters, FLOPs, input and output shapes."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="parameters, FLOPs and shapes of a preset")
    p.add_argument("preset", help="a shipped preset, e.g. modelnet40, scanobjectnn, shapenetpart, synthetic")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def _addmm_flops(self_shape, a_shape, b_shape, out_shape=None, **kwargs) -> int:
    """FLOPs of ``self += a @ b`` (``[m, k] @ [k, n]``): ``2 m k n``, as the counter's ``addmm``."""
    return 2 * a_shape[0] * a_shape[1] * b_shape[1]


def model_info(preset: str) -> dict:
    """Parameter counts, forward FLOPs per shape and I/O shapes of a preset's model."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from ..models import create_model, load_preset

    torch.manual_seed(0)
    spec = load_preset(preset)["model"]
    model = create_model(preset=preset)
    n = int(spec.get("num_points", 1024))
    channels = 6 if "normal" in spec.get("input_features", ["xyz"]) else 3
    seg = spec["name"] == "pointenet-partseg"

    def inputs(batch, training=False):
        if hasattr(model, "example_inputs"):  # structured inputs (the detector: frames, boxes, labels)
            return model.example_inputs(batch, training)
        pts = torch.rand(batch, n, channels)
        return (pts, torch.zeros(batch, dtype=torch.long)) if seg else (pts,)

    model.train()
    out = model(*inputs(2, True))
    (out["loss"] if isinstance(out, dict) else out.sum()).backward()
    active = sum(p.numel() for p in model.parameters() if p.grad is not None)
    model.eval()
    # the eval path accumulates some products in place (addmm_), which the counter does not
    # know: count them as the addmm they are
    in_place = {torch.ops.aten.addmm_: _addmm_flops}
    with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=in_place) as counter:
        first = inputs(1)
        out = model(*first)
    info = {"preset": preset, "model": spec["name"],
            "params": sum(p.numel() for p in model.parameters() if p.requires_grad),
            "params_active": active, "flops": int(counter.get_total_flops()),
            "input_shape": list(first[0].shape),
            # the detector returns one dict per frame: report [frames, K, 7] of its boxes
            "output_shape": list(out.shape) if isinstance(out, torch.Tensor) else [len(out), *out[0]["boxes"].shape]}
    if getattr(model, "plugin", None) is not None:
        info["params_plugin"] = sum(p.numel() for p in model.plugin.parameters() if p.requires_grad)
    return info


def run(args) -> int:
    info = model_info(args.preset)
    if args.json:
        print(json.dumps(info))
    else:
        for k, v in info.items():
            print(f"{k:>14}: {v:,}" if isinstance(v, int) else f"{k:>14}: {v}")
    return 0
