"""``pointenet detect predict (--checkpoint CKPT | --model det-sim) [--data kitti:ROOT] --out DIR [--bev-png DIR]``.

Writes one KITTI result file per frame (``DIR/<frame_id>.txt``: 15 label columns plus the score,
the format ``pointenet.metrics.kitti.evaluate_folder`` and the KITTI devkit read).
"""

from __future__ import annotations

import json

from ..engine.predict import predict_folder

__all__ = ["add_parser", "run", "predict_folder"]


def add_parser(sub) -> None:
    p = sub.add_parser("predict", help="write KITTI-format detections of a trained detector")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a detection checkpoint (best.pt / last.pt)")
    src.add_argument("--model", help="a shipped detector, e.g. det-sim")
    p.add_argument("--data", help="data spec, e.g. kitti:/path/to/kitti (default: the checkpoint's own)")
    p.add_argument("--split", default="val",
                   help="train, val, test (ImageSets, else every frame of training/), training or testing "
                        "(a whole folder); default val")
    p.add_argument("--out", required=True, help="folder for the result files")
    p.add_argument("--bev-png", metavar="DIR", help="also write a bird's-eye-view PNG per frame into DIR")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args) -> int:
    summary = predict_folder(args.checkpoint, args.data, args.out, split=args.split, bev_dir=args.bev_png,
                             batch_size=args.batch_size, progress=not args.no_progress, device=args.device,
                             shipped=args.model)
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k != "frame_ids"}))
    else:
        print(f"wrote {summary['frames']} result files ({summary['detections']} detections) to {summary['out']}")
    return 0
