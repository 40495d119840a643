"""``pointenet detect simulate --out DIR``: write a simulated KITTI-format LiDAR data set.

The frames come from :mod:`pointenet.data.lidar_sim` (a 64-beam spinning LiDAR ray-cast in
procedural street scenes); the tree it writes is read by ``--data kitti:DIR``.
"""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="write simulated KITTI-format LiDAR frames with labels")
    p.add_argument("--out", required=True, help="output root (gets training/ and ImageSets/)")
    p.add_argument("--frames", type=int, default=200, help="number of frames (default 200)")
    p.add_argument("--seed", type=int, default=0, help="random seed; frame i is simulate_frame((seed, i))")
    p.add_argument("--val-fraction", type=float, default=0.2,
                   help="fraction of the frames listed in ImageSets/val.txt (default 0.2)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty OUT/training")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..data.lidar_sim import write_simulated_kitti

    summary = write_simulated_kitti(args.out, args.frames, seed=args.seed, val_fraction=args.val_fraction,
                                    overwrite=args.overwrite)
    if args.json:
        print(json.dumps(summary))
    else:
        objects = ", ".join(f"{k} {v}" for k, v in summary["objects"].items())
        print(f"wrote {summary['frames']} frames ({summary['train']} train, {summary['val']} val) to "
              f"{summary['root']} in {summary['seconds']:.1f} s ({summary['frames_per_minute']:.0f} frames/min), "
              f"{summary['points_per_frame']:.0f} points per frame; labels: {objects}")
    return 0
