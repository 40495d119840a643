"""A trained detector over a whole split: one KITTI result file (and optionally a bird's-eye-view
PNG) per frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch.utils.data import DataLoader

from ..data.build import build_split
from ..data.kitti import write_detections
from ..tasks import detection
from .checkpoint import open_model
from .runtime import select_device


def predict_folder(checkpoint: str | Path | None, data_spec: str | None, out_dir: str | Path, split: str = "val",
                   bev_dir: str | Path | None = None, batch_size: int = 1, progress: bool = False,
                   device: str = "auto", shipped: str | None = None) -> dict[str, Any]:
    """Detect every frame of ``split`` of ``data_spec`` (default: the checkpoint's own data) with a
    trained ``checkpoint`` (or the ``shipped`` model of that name, e.g. ``det-sim``) and write one
    KITTI result file per frame into ``out_dir`` (``<frame_id>.txt``, 16 columns with the score;
    empty when nothing is detected), and optionally a bird's-eye-view PNG per frame into ``bev_dir``.

    Returns ``{"frames", "detections", "out", "frame_ids", "label_dir"}`` (``label_dir``: the
    split's ``label_2`` folder when the data are a labelled KITTI tree, else None; evaluate with
    :func:`pointenet.metrics.kitti.evaluate_folder(label_dir, out, frame_ids)`).
    """
    model, ckpt, name = open_model(checkpoint, shipped)
    if ckpt["task"] != "detection":
        raise ValueError(f"{name}: not a detection checkpoint (task {ckpt.get('task')!r})")
    model = model.to(select_device(device))
    ds = build_split(ckpt["config"], split, data_spec)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=detection.collate)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if bev_dir is not None:
        Path(bev_dir).mkdir(parents=True, exist_ok=True)
    ids, total = [], 0
    for frame, boxes, names, scores, _ in detection.predict(model, loader, progress):
        fid = str(frame["frame_id"])
        write_detections(out_dir / f"{fid}.txt", boxes, names, scores, frame["calib"], frame["image_size"])
        ids.append(fid)
        total += len(boxes)
        if bev_dir is not None:
            from .plots import bev_png

            bev_png(Path(bev_dir) / f"{fid}.png", frame["points"], frame["gt_boxes"], boxes,
                    title=f"{fid}: {len(boxes)} detections (red), ground truth (green)")
    kitti = getattr(ds, "kitti", None)
    label_dir = kitti.label_dir if kitti is not None and kitti.has_labels else None
    return {"frames": len(ids), "detections": total, "out": str(out_dir), "frame_ids": ids,
            "label_dir": str(label_dir) if label_dir else None}
