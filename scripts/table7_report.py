"""Tabulate the Table 7 ablation runs of scripts/table7_ablation.sh (markdown on stdout).

    python scripts/table7_report.py [OUT]      (default runs/det-ablation)

For each preset: parameters (total, the plug-in's own, the extra over the detector alone), the
test-split Car 3D AP_R40 easy / moderate / hard, the mean over classes, wall time; then the
analysis tables: Car 3D AP by distance and the foreground segmentation IoU (stage 1 and the
plug-in's DSE) by distance, from a re-evaluation of each best.pt on the test split (cached in
OUT/<preset>/analysis.json).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PRESETS = ("det-sim", "det-sim-mge", "det-sim-mge-dse-nod", "det-sim-mge-dse")
ROWS = {"det-sim": "PointRCNN (slim)", "det-sim-mge": "+ MGE", "det-sim-mge-dse-nod": "+ MGE + DSE w/o d",
        "det-sim-mge-dse": "+ MGE + DSE w/ d"}


RANGES = ("0_20", "20_40", "40_inf")


def _by_range(an: list[dict], key: str) -> str:
    """Mean over seeds of ``an[i][key][range]`` for each range, as three table cells (dashes when
    the runs have no such entry, e.g. no DSE)."""
    import numpy as np

    if not an[0].get(key):
        return "– | – | –"
    return " | ".join(f"{np.mean([a[key][k] for a in an]):.3f}" for k in RANGES)


def analysis(run: Path) -> dict:
    """Extended test-split metrics of ``run/best.pt`` (cached)."""
    cache = run / "analysis.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    import torch
    from torch.utils.data import DataLoader

    from pointenet.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from pointenet.engine.trainer import build_split
    from pointenet.tasks import detection as T

    torch.set_num_threads(1)
    ckpt = load_checkpoint(run / "best.pt")
    model = model_from_checkpoint(ckpt)
    cfg = ckpt["config"]
    cfg["data"]["cache"] = str(run.parent / "cache")
    ds = build_split(cfg, "test")
    loader = DataLoader(ds, batch_size=2, collate_fn=T.collate)
    res = T.evaluate(model, loader, ds)
    res.update(seg_ap(model, loader))
    cache.write_text(json.dumps(res, indent=2))
    return res


def _ap(scores, labels) -> float:
    """Average precision (area under the precision-recall curve, step-wise) of binary labels."""
    import numpy as np

    order = np.argsort(-np.asarray(scores), kind="stable")
    y = np.asarray(labels, bool)[order]
    if not y.any():
        return 0.0
    tp = np.cumsum(y)
    return float((tp[y] / (np.flatnonzero(y) + 1)).mean())


def seg_ap(model, loader) -> dict:
    """Threshold-free foreground segmentation quality: AP of the stage-1 scores and of the DSE
    probabilities against the stage-1 targets (ignored points left out), per distance range."""
    import numpy as np
    import torch

    from pointenet.tasks import detection as T

    bins = {"0_20": (0, 20), "20_40": (20, 40), "40_inf": (40, 1e9)}
    acc = {k: {"seg": [], "dse": [], "y": []} for k in bins}
    for frame, _, _, _, det in T.predict(model, loader):
        fg = T._seg_targets(frame["points"], frame["gt_boxes"], frame["gt_names"], model.classes,
                            model.rpn_cfg["gt_margin"])
        rng = frame["points"][:, :2].norm(dim=1)
        for k, (lo, hi) in bins.items():
            m = (fg >= 0) & (rng >= lo) & (rng < hi)
            acc[k]["y"].append(fg[m] == 1)
            acc[k]["seg"].append(det["seg_scores"].cpu()[m])
            if det.get("dse_scores") is not None:
                acc[k]["dse"].append(det["dse_scores"].cpu()[m])
    out = {"seg_ap_by_range": {}, "dse_ap_by_range": {} if acc["0_20"]["dse"] else None}
    for k, a in acc.items():
        y = torch.cat(a["y"]).numpy()
        out["seg_ap_by_range"][k] = _ap(torch.cat(a["seg"]).numpy(), y)
        if a["dse"]:
            out["dse_ap_by_range"][k] = _ap(torch.cat(a["dse"]).numpy(), y)
        out.setdefault("fg_points_by_range", {})[k] = int(np.sum(y))
    return out


def _runs(root: Path, preset: str) -> list[tuple[int, Path]]:
    """Finished runs of a preset: ``[(seed, folder)]``, seed 0 first."""
    found = [(0, root / preset)] + [(int(d.name.rsplit("-s", 1)[1]), d) for d in root.glob(f"{preset}-s*")]
    return sorted((s, d) for s, d in found if (d / "metrics.json").is_file())


def _mean_std(values) -> str:
    import numpy as np

    v = np.asarray(values, float)
    return f"{v.mean():.2f} ± {v.std(ddof=1):.2f}" if len(v) > 1 else f"{v.mean():.2f}"


def main(out: str = "runs/det-ablation") -> None:
    import numpy as np

    from pointenet.cli.info import model_info

    root = Path(out)
    done = {p: _runs(root, p) for p in PRESETS}
    base = model_info("det-sim")["params"]
    print("Seed 0 (test split, 100 frames):\n")
    print("| row | preset | params | plug-in | extra | Car easy | Car mod. | Car hard | mean mod. (3 classes) "
          "| best epoch | wall (s) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for p in PRESETS:
        if not done[p] or done[p][0][0] != 0:
            print(f"| {ROWS[p]} | `{p}` | not finished |")
            continue
        run = done[p][0][1]
        m, info = json.loads((run / "metrics.json").read_text()), model_info(p)
        wall = (run / "wall.txt").read_text().strip() if (run / "wall.txt").is_file() else "?"
        print(f"| {ROWS[p]} | `{p}` | {info['params']:,} | {info.get('params_plugin', 0):,} | "
              f"{info['params'] - base:+,} | {m['test_car_3d_easy']:.2f} | {m['test_car_3d_moderate']:.2f} | "
              f"{m['test_car_3d_hard']:.2f} | {m['test_mean_3d_moderate']:.2f} | {m['best_epoch']} | {wall} |")
    print("\nAll seeds (test split; mean ± sample std over seeds, then the per-seed values):\n")
    print("| row | seeds | Car 3D easy | Car 3D mod. | Car 3D hard | mean 3D mod. | Car BEV mod. | Car 3D mod. per seed |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for p in PRESETS:
        ms = [json.loads((d / "metrics.json").read_text()) for _, d in done[p]]
        if not ms:
            continue
        col = lambda k: _mean_std([m[f"test_{k}"] for m in ms])  # noqa: E731
        per = ", ".join(f"s{s}: {m['test_car_3d_moderate']:.2f}" for (s, _), m in zip(done[p], ms))
        print(f"| {ROWS[p]} | {len(ms)} | {col('car_3d_easy')} | {col('car_3d_moderate')} | {col('car_3d_hard')} "
              f"| {col('mean_3d_moderate')} | {col('car_bev_moderate')} | {per} |")
    print("\nAnalysis (test split, mean over seeds): Car 3D AP_R40 moderate by distance, foreground IoU "
          "(score > 0.5) of the stage-1 segmentation and of the plug-in's DSE by distance:\n")
    print("| row | seeds | Car 0-20 m | 20-40 m | 40 m+ | Ped 3D mod. | Cyc 3D mod. | seg IoU 0-20 | 20-40 | 40+ "
          "| DSE IoU 0-20 | 20-40 | 40+ |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for p in PRESETS:
        an = [analysis(d) for _, d in done[p]]
        if not an:
            continue
        avg = lambda f: float(np.mean([f(a) for a in an]))  # noqa: E731
        car = " | ".join(f"{avg(lambda a: a[f'car_3d_mod_{k}']):.2f}" for k in RANGES)
        print(f"| {ROWS[p]} | {len(an)} | {car} | {avg(lambda a: a['ped_3d_moderate']):.2f} | "
              f"{avg(lambda a: a['cyc_3d_moderate']):.2f} | {_by_range(an, 'seg_iou_by_range')} | "
              f"{_by_range(an, 'dse_iou_by_range')} |")

    print("\nForeground segmentation AP (threshold-free; test split, mean over seeds) by distance:\n")
    print("| row | stage-1 AP 0-20 | 20-40 | 40+ | DSE AP 0-20 | 20-40 | 40+ |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for p in PRESETS:
        an = [analysis(d) for _, d in done[p]]
        if not an:
            continue
        seg, dse = _by_range(an, "seg_ap_by_range"), _by_range(an, "dse_ap_by_range")
        print(f"| {ROWS[p]} | {seg} | {dse} |")
    if done["det-sim"]:
        fg = analysis(done["det-sim"][0][1])["fg_points_by_range"]
        print(f"\nForeground points of the test split by range (4,096 sampled per frame): {fg}")


if __name__ == "__main__":
    main(*sys.argv[1:])
