"""``pointenet export (--checkpoint CKPT | --model NAME) --format onnx|torchscript --out FILE``.

The exported graph takes ``points [B, N, C]`` (and ``category [B]`` int64 ids for part
segmentation) with a dynamic batch size ``B``; ``N`` is fixed to the model's ``num_points``.
FPS and kNN are recorded as tensor ops (the optional ``fpsample`` backend is bypassed).
"""

from __future__ import annotations

import json
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="export a checkpoint to ONNX or TorchScript")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a best.pt / last.pt file")
    src.add_argument("--model", help="a shipped model, e.g. modelnet10")
    p.add_argument("--format", required=True, choices=["onnx", "torchscript"])
    p.add_argument("--out", required=True, help="output file (.onnx / .pt)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def example_inputs(model, task: str, batch: int = 2) -> tuple:
    import torch

    channels = 6 if "normal" in model.input_features else 3
    pts = torch.rand(batch, model.num_points, channels, generator=torch.Generator().manual_seed(0))
    return (pts, torch.zeros(batch, dtype=torch.long)) if task == "partseg" else (pts,)


def export(model, task: str, fmt: str, out: str | Path) -> Path:
    """Write ``model`` (eval mode) to ``out`` as ONNX or TorchScript; returns the path."""
    import torch

    from ..nn.mge import MLGA

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    inputs = example_inputs(model.eval(), task)
    chunk, MLGA.chunk_bytes = MLGA.chunk_bytes, 1 << 62  # one chunk: a smaller graph
    try:
        with torch.no_grad():
            if fmt == "torchscript":
                torch.jit.trace(model, inputs, check_trace=False).save(str(out))
            else:
                names = ["points", "category"][: len(inputs)]
                torch.onnx.export(model, inputs, str(out), dynamo=False, input_names=names,
                                  output_names=["logits"], opset_version=17,
                                  dynamic_axes={**{n: {0: "batch"} for n in names}, "logits": {0: "batch"}})
    finally:
        MLGA.chunk_bytes = chunk
    return out


def run(args) -> int:
    from ..engine.checkpoint import open_model

    model, ckpt, name = open_model(args.checkpoint, args.model)
    if args.format == "onnx":
        try:
            import onnx  # noqa: F401
        except ImportError:
            raise ImportError("ONNX export needs onnx: pip install 'pointenet[onnx]'") from None
    path = export(model, ckpt.get("task", "classification"), args.format, args.out)
    info = {"source": name, "format": args.format, "out": str(path), "bytes": path.stat().st_size}
    print(json.dumps(info) if args.json else f"wrote {path} ({info['bytes']:,} bytes, {args.format})")
    return 0
