"""Tutorial: export a PointeNet model to ONNX, run it with onnxruntime, and compare with PyTorch.

The whole network, farthest point sampling, kNN and the 3x3 eigen-decomposition of the
pseudo-normals included, is written with ordinary tensor operations, so it exports to one ONNX
graph that runs anywhere onnxruntime does, with no PyTorch and no custom operators. The graph
takes ``points [B, N, 3]`` (``N`` fixed to the model's ``num_points``, the batch ``B`` free) and
returns the logits ``[B, num_classes]``.

This script

1. loads the shipped ``modelnet10`` classifier (or ``--checkpoint``; with ``--tiny`` a small
   randomly initialised classifier, for speed),
2. exports it with ``pointenet.cli.export.export`` (what ``pointenet export --format onnx`` runs),
3. runs the graph in onnxruntime on a batch of a size other than the one it was traced with,
4. compares the logits and the predicted classes with PyTorch's, and times both.

Needs ``pip install 'pointenet[onnx]'`` (onnx, onnxruntime). Run::

    python examples/export_onnx.py                      # the shipped modelnet10 classifier
    python examples/export_onnx.py --checkpoint runs/mine/best.pt --out mine.onnx
    python examples/export_onnx.py --tiny               # a few seconds: what the tests run

The command line does step 2 alone: ``pointenet export --model modelnet10 --format onnx --out m.onnx``.
The last line printed is ``result: {...}`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from pointenet.cli.export import export
from pointenet.data.synthetic import make_sample
from pointenet.data.transforms import normalize_unit_sphere
from pointenet.engine.checkpoint import open_model
from pointenet.models import create_model


def tiny_model() -> torch.nn.Module:
    """A small classifier with all three geometry branches (random weights, batch-norm statistics
    warmed up on a few generated clouds so that the outputs are not trivially constant)."""
    torch.manual_seed(0)
    model = create_model("pointenet-cls", num_classes=5, num_points=128, embed_dim=12, k=8,
                         reducers=[2, 2, 2], dim_expansion=[2, 2, 1], blocks=[1, 1, 1],
                         surface_neighbours=[8, 4, None], head_dims=[32], maa_tail="linear")
    model.train()
    with torch.no_grad():
        model(clouds(8, 128, seed=1))
    return model.eval()


def clouds(batch: int, n_points: int, seed: int = 0) -> torch.Tensor:
    """``[batch, n_points, 3]`` generated shapes, normalised as the readers normalise files."""
    pts = [normalize_unit_sphere(make_sample(i, "test", n_points, seed=seed)[0]) for i in range(batch)]
    return torch.from_numpy(np.stack(pts))


def best_time(run, repeat: int = 3) -> float:
    """The shortest of ``repeat`` timed calls of ``run``, in seconds."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--model", default=None, help="a shipped model (default: modelnet10)")
    src.add_argument("--checkpoint", help="a best.pt written by pointenet train")
    parser.add_argument("--out", help="the .onnx file to write (default: a temporary file)")
    parser.add_argument("--batch", type=int, default=3, help="batch size of the comparison")
    parser.add_argument("--tiny", action="store_true", help="a small random model, for CI")
    args = parser.parse_args(argv)
    try:
        import onnxruntime as ort
    except ImportError:
        print("this tutorial needs onnxruntime: pip install 'pointenet[onnx]'", file=sys.stderr)
        return 1

    if args.tiny and not (args.model or args.checkpoint):
        model, task, name = tiny_model(), "classification", "tiny random classifier"
    else:
        model, ckpt, name = open_model(args.checkpoint, None if args.checkpoint else (args.model or "modelnet10"))
        task = ckpt.get("task", "classification")
        if task != "classification":
            print("this tutorial compares classifiers; for part segmentation pass category ids too",
                  file=sys.stderr)
            return 1
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="pointenet-onnx-")) / "model.onnx"

    start = time.time()
    with warnings.catch_warnings():  # the tracer's notes on loops and indexing; the comparison below checks the graph
        warnings.simplefilter("ignore")
        export(model, task, "onnx", out)
    print(f"exported {name} to {out} ({out.stat().st_size:,} bytes) in {time.time() - start:.1f} s")

    x = clouds(args.batch, model.num_points)
    with torch.no_grad():
        ref = model(x).numpy()
        t_torch = best_time(lambda: model(x))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch.get_num_threads()  # the cores PyTorch uses
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # idle threads sleep between runs
    session = ort.InferenceSession(str(out), opts, providers=["CPUExecutionProvider"])
    inp = session.get_inputs()[0]
    print(f"graph input {inp.name} {inp.shape}, output {session.get_outputs()[0].name} "
          f"{session.get_outputs()[0].shape}")
    (got,) = session.run(None, {inp.name: x.numpy()})
    t_ort = best_time(lambda: session.run(None, {inp.name: x.numpy()}))

    diff = float(np.abs(got - ref).max())
    same = bool((got.argmax(1) == ref.argmax(1)).all())
    print(f"batch {args.batch}: max |onnxruntime - torch| = {diff:.2e} (logits up to {np.abs(ref).max():.2f}); "
          f"same predicted classes: {same}")
    print(f"time for the batch (best of 3, after a first run): torch {t_torch * 1000:.0f} ms, "
          f"onnxruntime {t_ort * 1000:.0f} ms")
    print("result: " + json.dumps({"model": name, "onnx": str(out), "batch": args.batch, "max_abs_diff": diff,
                                   "same_argmax": same, "output_shape": list(got.shape)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
