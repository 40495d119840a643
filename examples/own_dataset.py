"""Tutorial: train PointeNet on your own folder of point files, evaluate it, and predict.

Your data set is a folder tree ``ROOT/<class>/<split>/<file>``: one sub-folder per class, each
with ``train/`` (and optionally ``val/`` and ``test/``) holding point files in any supported
format (``.pcd``, ``.ply``, ``.off``, ``.npy``, ``.txt``/``.xyz``/``.pts``/``.csv``, mixed
freely). Without ``val/``, 10 % of each class of ``train/`` is held out for model selection.

This script

1. writes a small demo tree of procedurally generated shapes in four file formats (or uses
   the ROOT you give it),
2. trains a compact PointeNet classifier on it with the library API (``Trainer``),
3. evaluates the best checkpoint on the test split,
4. predicts the label of individual files, as ``pointenet predict`` does,

and prints the equivalent ``pointenet`` commands. Run::

    python examples/own_dataset.py                 # demo tree in a temporary folder, a few minutes
    python examples/own_dataset.py /data/my_shapes --out runs/my_shapes --epochs 20   # run in runs/my_shapes/run
    python examples/own_dataset.py --tiny          # fewer, smaller clouds (under a minute): what the tests run

The last line printed is ``result: {...}`` (JSON) with the test metrics and the predictions.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from pointenet.data.io import read_points, write_pcd, write_ply
from pointenet.data.synthetic import make_sample
from pointenet.data.transforms import normalize_unit_sphere, resample
from pointenet.engine.checkpoint import open_model
from pointenet.engine.config import load_config
from pointenet.engine.trainer import Trainer, build_split
from pointenet.tasks import classification

DEMO_CLASSES = ("sphere", "cube", "cylinder", "torus")


def write_demo_tree(root: Path, per_class_train: int, per_class_test: int, n_points: int) -> list[Path]:
    """Write ``root/<class>/{train,test}/<class>_NNNN.<fmt>``; returns the test files."""
    writers = [lambda p, x: write_pcd(p.with_suffix(".pcd"), x),
               lambda p, x: write_ply(p.with_suffix(".ply"), x),
               lambda p, x: (np.save(p.with_suffix(".npy"), x), p.with_suffix(".npy"))[1],
               lambda p, x: (np.savetxt(p.with_suffix(".txt"), x, fmt="%.6f"), p.with_suffix(".txt"))[1]]
    test_files = []
    for split, count in (("train", per_class_train), ("test", per_class_test)):
        for i in range(count * len(DEMO_CLASSES)):
            points, label = make_sample(i, split, n_points, seed=7, classes=DEMO_CLASSES)
            name = DEMO_CLASSES[label]
            folder = root / name / split
            folder.mkdir(parents=True, exist_ok=True)
            path = writers[i % len(writers)](folder / f"{name}_{i:04d}", points)
            if split == "test":
                test_files.append(Path(path))
    return test_files


def predict_files(model, classes: list[str], files: list[Path]) -> list[dict]:
    """What ``pointenet predict`` does for each file: read, resample, normalise, classify."""
    out = []
    for path in files:
        pts = normalize_unit_sphere(resample(read_points(path, n_samples=model.num_points), model.num_points))
        with torch.no_grad():
            prob = model(torch.from_numpy(pts)[None]).softmax(-1)[0]
        k = int(prob.argmax())
        out.append({"file": path.name, "label": classes[k], "probability": round(float(prob[k]), 4)})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", help="your ROOT/<class>/<split>/<file> tree (default: write a demo tree)")
    parser.add_argument("--out", help="folder for the run (OUT/run) and the demo tree (OUT/data); "
                        "default: a new temporary folder")
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--tiny", action="store_true", help="fewer and smaller clouds (under a minute on one core), for CI")
    args = parser.parse_args(argv)

    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="pointenet-own-"))
    n_points = 128 if args.tiny else 512
    if args.root:
        root = Path(args.root)
        test_files = sorted(p for p in root.glob("*/test/*") if p.is_file())[:8] or \
            sorted(p for p in root.glob("*/train/*") if p.is_file())[:8]
    else:
        root = work / "data"
        test_files = write_demo_tree(root, per_class_train=30 if args.tiny else 60,
                                     per_class_test=5 if args.tiny else 15, n_points=n_points)
        print(f"wrote a demo tree of {len(DEMO_CLASSES)} classes under {root}")
    out = work / "run"

    # 1. The config: a preset, then overrides, exactly as `pointenet train key=value ...` builds it.
    # The `synthetic` preset's model (309,644 parameters) and recipe (AdamW, cosine schedule,
    # augmentation); any key can be overridden, see the configuration page of the docs.
    overrides = [f"data.num_points={n_points}", f"train.epochs={args.epochs or 10}", "train.batch_size=16"]
    cfg = load_config(preset="synthetic", overrides=overrides)
    cfg["data"] = {"spec": f"folder:{root}", "num_points": n_points}   # the folder data set

    # 2. Train. num_classes comes from the class folders; best.pt is chosen on the val split.
    trainer = Trainer(cfg, out, progress=False)
    print(f"training on {len(trainer.train_set)} files ({trainer.train_set.num_classes} classes: "
          f"{', '.join(trainer.train_set.classes)}), validating on {len(trainer.val_set)}")
    metrics = trainer.fit()
    print(f"best val OA {metrics['val_oa']:.3f} at epoch {metrics['best_epoch']} of {metrics['epochs']}")

    # 3. Evaluate best.pt on the test split (what `pointenet eval --split test` does).
    model, ckpt, _ = open_model(out / "best.pt")
    split = "test"
    try:
        test_set = build_split(ckpt["config"], split)
    except ValueError:  # a tree without test/ folders: report the validation split instead
        split = "val"
        test_set = build_split(ckpt["config"], split)
    res = classification.evaluate(model, DataLoader(test_set, batch_size=32), test_set)
    print(f"{split} OA {res['oa']:.3f}, {split} mAcc {res['macc']:.3f} on {len(test_set)} files")

    # 4. Predict single files (what `pointenet predict` does).
    predictions = predict_files(model, ckpt["classes"], test_files)
    for p in predictions:
        print(f"  {p['file']:<20} {p['label']:<10} {p['probability']:.3f}")

    print("the same with the command line:")
    print(f"  pointenet train --preset synthetic --data folder:{root} --out {out} "
          + " ".join(overrides))
    print(f"  pointenet eval --checkpoint {out / 'best.pt'} --split {split}")
    print(f"  pointenet predict --checkpoint {out / 'best.pt'} " + " ".join(str(f) for f in test_files[:2]))
    print("result: " + json.dumps({"train_files": len(trainer.train_set), "classes": ckpt["classes"],
                                   "val_oa": metrics["val_oa"], "eval_split": split,
                                   "oa": res["oa"], "macc": res["macc"],
                                   "checkpoint": str(out / "best.pt"), "predictions": predictions}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
