"""A trained detector's inference options scored on a labelled split, without retraining: the
proposal NMS threshold and count, the final NMS, the detection cap.

    python scripts/det_inference_sweep.py CHECKPOINT [--split val] [--frames N] [--sampling RULE]
        [--json] [--set rpn.nms_test=0.7,rpn.post_nms_test=100 --set rcnn.max_detections=100 ...]

Each ``--set`` is one row: comma-separated ``SECTION.KEY=VALUE`` overrides of the model's
inference options (``rpn`` / ``rcnn`` for PointRCNN, ``head`` for the single stage; values read as
YAML); the first row is always the checkpoint's own options. Frames: the checkpoint's own
``--split`` (``data`` section of its config; default ``val``, so that the choice is made without
the test split), the first ``--frames`` of them (default all), their points chosen by the
checkpoint's ``data.sampling`` rule or by ``--sampling`` (``far``, ``random``, ``stratified``,
``range_weighted``: which 8,192 of a frame's points the detector sees). Prints 3D AP_R40 (Car easy /
moderate / hard, Pedestrian and Cyclist moderate, mean moderate) and seconds per frame per row;
``--json`` gives every scalar metric of ``pointenet.tasks.detection.evaluate`` (BEV, by range).
The options are read at every forward pass, so one loaded model serves every row.
"""

from __future__ import annotations

import argparse
import json
import time

import yaml

#: Option sections a row may set, by model attribute.
SECTIONS = {"rpn": "rpn_cfg", "rcnn": "rcnn_cfg", "head": "head_cfg"}
COLUMNS = ("car_3d_easy", "car_3d_moderate", "car_3d_hard", "ped_3d_moderate", "cyc_3d_moderate",
           "mean_3d_moderate")


def parse_row(text: str) -> dict[str, dict]:
    """``"rpn.nms_test=0.7,rcnn.max_detections=100"`` -> ``{"rpn": {"nms_test": 0.7}, "rcnn": {...}}``."""
    row: dict[str, dict] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in SECTIONS:
            raise SystemExit(f"--set expects SECTION.KEY=VALUE with SECTION one of {sorted(SECTIONS)}, got {item!r}")
        row.setdefault(section, {})[name] = yaml.safe_load(value)
    return row


def apply_row(model, row: dict[str, dict]) -> dict[str, dict]:
    """Set the row's options on ``model`` (its ``rpn_cfg`` / ``rcnn_cfg`` / ``head_cfg`` dicts) and
    return the values they replace, so that :func:`apply_row` with them restores the model."""
    old: dict[str, dict] = {}
    for section, values in row.items():
        cfg = getattr(model, SECTIONS[section], None)
        if cfg is None:
            raise SystemExit(f"this model has no {section!r} options")
        unknown = sorted(set(values) - set(cfg))
        if unknown:
            raise SystemExit(f"unknown {section} option(s) {unknown}; known: {sorted(cfg)}")
        old[section] = {k: cfg[k] for k in values}
        cfg.update(values)
    return old


def sweep(model, ds, rows: list[dict], batch_size: int = 2) -> list[dict]:
    """Each row's metrics (:func:`pointenet.tasks.detection.evaluate`) on ``ds`` and seconds per frame."""
    from torch.utils.data import DataLoader

    from pointenet.tasks import detection as T

    out = []
    for row in rows:
        old = apply_row(model, row)
        start = time.perf_counter()
        res = T.evaluate(model, DataLoader(ds, batch_size=batch_size, collate_fn=T.collate), ds)
        seconds = (time.perf_counter() - start) / len(ds)
        apply_row(model, old)
        scalars = {k: float(v) for k, v in res.items() if isinstance(v, (int, float))}
        out.append({"set": row, **scalars, "s_per_frame": seconds})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--split", default="val", choices=["train", "val", "test"])
    p.add_argument("--frames", type=int, help="the first N frames of the split (default: all)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE[,...]",
                   help="one row of overrides (repeat for more rows)")
    p.add_argument("--sampling", help="the frames' point-sampling rule (default: the checkpoint's)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    import torch
    from torch.utils.data import Subset

    from pointenet.data.build import build_split
    from pointenet.engine.checkpoint import open_model

    rows = [{}] + [parse_row(s) for s in a.set]
    model, ckpt, _ = open_model(a.checkpoint)
    config = ckpt["config"]
    if a.sampling:
        config = {**config, "data": {**config["data"], "sampling": a.sampling}}
    ds = build_split(config, a.split, None)
    if a.frames:
        ds = Subset(ds, range(min(a.frames, len(ds))))
    torch.manual_seed(0)
    res = sweep(model, ds, rows)
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{len(ds)} {a.split} frames ({config['data'].get('sampling')} sampling), 3D AP_R40\n")
    print("| options | Car easy | Car mod. | Car hard | Ped. mod. | Cyc. mod. | mean mod. | s / frame |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in res:
        name = ", ".join(f"{s}.{k}={v}" for s, kv in r["set"].items() for k, v in kv.items()) or "checkpoint's own"
        print(f"| {name} | " + " | ".join(f"{r[k]:.1f}" for k in COLUMNS) + f" | {r['s_per_frame']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
