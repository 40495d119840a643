"""``pointenet detect eval --data kitti:ROOT --predictions DIR [--split training] [--imageset val] [--json]``.

KITTI AP (3D, BEV, 2D box; R40 and R11; easy / moderate / hard) of a folder of result files
against ``ROOT/<split>/label_2``, with the official devkit's rules (:mod:`pointenet.metrics.kitti`).
"""

from __future__ import annotations

import json
from pathlib import Path

LAYOUT = "ROOT/<split>/label_2/<frame>.txt (and optionally ROOT/ImageSets/<imageset>.txt)"


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="KITTI AP (3D / BEV / 2D, R40 and R11) of a folder of result files")
    p.add_argument("--data", required=True, metavar="kitti:ROOT",
                   help=f"KITTI object data set; ground truth is read from {LAYOUT}")
    p.add_argument("--predictions", required=True, metavar="DIR",
                   help="result files, one <frame>.txt per frame with 16 columns (label + score); "
                        "a missing file means no detections in that frame")
    p.add_argument("--split", default="training", help="folder under ROOT holding label_2 (default: training)")
    p.add_argument("--imageset", metavar="NAME",
                   help="evaluate the frames listed in ROOT/ImageSets/NAME.txt, e.g. val "
                        "(default: every frame in label_2)")
    p.add_argument("--classes", default="Car,Pedestrian,Cyclist",
                   help="comma-separated classes (default: Car,Pedestrian,Cyclist)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def _root(spec: str) -> Path:
    kind, sep, root = spec.partition(":")
    if kind.lower() != "kitti" or not sep or not root:
        raise ValueError(f"--data must be kitti:ROOT (a KITTI object folder with {LAYOUT}), got {spec!r}")
    return Path(root)


def _frames(root: Path, imageset: str) -> list[str]:
    path = root / "ImageSets" / f"{imageset}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image set file; expected {LAYOUT}")
    ids = [line.strip() for line in path.read_text(encoding="ascii", errors="replace").splitlines()
           if line.strip()]
    if not ids:
        raise ValueError(f"{path}: lists no frames")
    return ids


def run(args) -> int:
    from ..metrics.kitti import evaluate_folder, format_table

    root = _root(args.data)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder; expected a KITTI object folder with {LAYOUT}")
    label_dir = root / args.split / "label_2"
    if not label_dir.is_dir():
        raise FileNotFoundError(f"{label_dir}: no such folder; expected ground truth in {LAYOUT}")
    pred = Path(args.predictions)
    if not pred.is_dir():
        raise FileNotFoundError(f"{pred}: no such predictions folder (one <frame>.txt result file per frame)")
    ids = _frames(root, args.imageset) if args.imageset else None
    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    result = evaluate_folder(label_dir, pred, ids, classes=classes)
    if args.json:
        print(json.dumps(result))
    else:
        n = len(ids) if ids is not None else len(list(label_dir.glob("*.txt")))
        print(f"KITTI AP (%), {n} frames: ground truth {label_dir}, predictions {pred}")
        print(format_table(result))
    return 0
