"""Statistics of the LiDAR street simulator (:mod:`pointenet.data.lidar_sim`) over N seeded frames.

    python scripts/sim_statistics.py [--frames 200] [--seed 0] [--split train|val|test|raw]

Frame ``i`` is ``simulate_frame((seed, SPLIT_CODES[split], i))``, the frames of the ``simulated``
detection data set (``--split raw``: ``simulate_frame((seed, i))``, the frames of ``pointenet
detect simulate --seed SEED``). Prints markdown tables, over the labelled objects (the annotation's
non-DontCare rows, i.e. ``gt_boxes`` / ``gt_names``):

* sizes per class: mean, standard deviation and range of l / w / h;
* headings per class: the share of objects within 1 / 3 degrees of a multiple of pi/2 in the LiDAR
  frame (axis-aligned), within 1 degree of 0 or pi, and the spread of the deviation from the
  nearest axis; the same relative to the road's axis (the street's heading);
* the ground: box bottoms (z - h/2: mean, std, per-frame range, share within 1 cm of the flat
  plane ``-sensor height``), the ground surface estimated from the lowest point of each 2 m BEV cell
  (5-40 m ahead, in the camera's view: their median, the share within 5 cm of the flat plane, and
  the per-frame range of their medians over 5 m bands of range), and, when the frame carries its ground model
  (``frame["ground"]``), that model's height range and steepest slope 0-60 m ahead;
* objects per frame per class, and DontCare regions;
* LiDAR points per labelled object by distance band (0-10, 10-20, 20-30, 30-40, 40+ m).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

CLASSES = ("Car", "Van", "Pedestrian", "Cyclist")
BANDS = ((0, 10), (10, 20), (20, 30), (30, 40), (40, math.inf))


def axis_deviation(yaw: np.ndarray, period: float = math.pi / 2) -> np.ndarray:
    """Absolute angle (degrees) from ``yaw`` to the nearest multiple of ``period``."""
    r = np.mod(yaw, period)
    return np.degrees(np.minimum(r, period - r))


def road_heading(seed) -> float:
    """The street's heading of frame ``seed`` (the first draws of the frame's generator)."""
    from pointenet.data.lidar_sim.street import generate_street

    return float(generate_street(np.random.default_rng(seed))[2]["heading"])


def lowest_point_ground(points: np.ndarray, calib, image_size, cell: float = 2.0) -> np.ndarray:
    """``[K, 2]``: planar range and lowest z of each ``cell`` BEV cell 5-40 m ahead in the camera's
    view with >= 5 points."""
    from pointenet.data.kitti import fov_mask

    p = points[fov_mask(points, calib, image_size)]
    p = p[(p[:, 0] > 5) & (p[:, 0] < 40)]
    key = np.floor(p[:, 0] / cell).astype(np.int64) * 100_000 + np.floor(p[:, 1] / cell).astype(np.int64)
    order = np.lexsort((p[:, 2], key))
    key, z = key[order], p[order, 2]
    first = np.r_[True, key[1:] != key[:-1]]
    starts = np.flatnonzero(first)
    counts = np.diff(np.r_[starts, len(key)])
    r = np.hypot(p[order, 0], p[order, 1])[starts]
    return np.stack([r, z[starts]], 1)[counts >= 5]


def ground_model_stats(ground) -> tuple[float, float]:
    """Height range (m) and steepest slope (%) of a ground model 0-60 m ahead, |y| <= 30 m."""
    x, y = np.meshgrid(np.linspace(0, 60, 121), np.linspace(-30, 30, 121), indexing="ij")
    z = ground.height(x, y)
    gx, gy = np.gradient(z, x[:, 0], y[0], edge_order=2)
    return float(z.max() - z.min()), float(100 * np.hypot(gx, gy).max())


def collect(n_frames: int, seed: int, split: str) -> dict:
    from pointenet.data.lidar_sim import Sensor, simulate_frame
    from pointenet.data.scenes import SPLIT_CODES

    height = Sensor().height
    rows = []           # (frame, class, l, w, h, yaw, yaw_road, bottom, distance, points)
    per_frame, dontcare, cell_z, cell_range, model, secs = [], [], [], [], [], []
    for i in range(n_frames):
        s = (seed, i) if split == "raw" else (seed, SPLIT_CODES[split], i)
        t0 = time.perf_counter()
        f = simulate_frame(s)
        secs.append(time.perf_counter() - t0)
        heading = road_heading(s)
        b, names = f["gt_boxes"], f["gt_names"]
        for k in range(len(b)):
            rows.append((i, names[k], b[k, 3], b[k, 4], b[k, 5], b[k, 6], b[k, 6] - heading,
                         b[k, 2] - b[k, 5] / 2, float(np.hypot(b[k, 0], b[k, 1])), int(f["gt_num_points"][k])))
        per_frame.append({c: int((names == c).sum()) for c in CLASSES})
        dontcare.append(int((f["annotation"]["name"] == "DontCare").sum()))
        rz = lowest_point_ground(f["points"], f["calib"], f["image_size"])
        cell_z.append(rz[:, 1])
        medians = [np.median(rz[(rz[:, 0] >= lo) & (rz[:, 0] < lo + 5), 1]) for lo in range(5, 40, 5)
                   if ((rz[:, 0] >= lo) & (rz[:, 0] < lo + 5)).sum() >= 3]
        if len(medians) >= 2:
            cell_range.append(max(medians) - min(medians))
        if f.get("ground") is not None:
            model.append(ground_model_stats(f["ground"]))
    return {"rows": rows, "per_frame": per_frame, "dontcare": dontcare, "cell_z": cell_z,
            "cell_range": cell_range, "model": model, "seconds": secs, "height": height}


def table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def report(d: dict, n_frames: int) -> str:
    rows = d["rows"]
    cls = np.array([r[1] for r in rows], dtype=object)
    a = np.array([r[2:] for r in rows], dtype=np.float64).reshape(-1, 8)
    lwh, yaw, yaw_road, bottom, dist, pts = a[:, 0:3], a[:, 3], a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    frame_of = np.array([r[0] for r in rows], dtype=np.int64)
    present = [c for c in CLASSES if (cls == c).any()]
    out = []

    def fmt(v, nd=2):
        return f"{v:.{nd}f}"

    out.append("### Sizes of labelled objects (m): mean ± std [min, max]\n")
    out.append(table(["class", "n", "l", "w", "h"], [
        [c, int((cls == c).sum())] + [f"{fmt(lwh[cls == c, j].mean())} ± {fmt(lwh[cls == c, j].std())} "
                                      f"[{fmt(lwh[cls == c, j].min())}, {fmt(lwh[cls == c, j].max())}]"
                                      for j in range(3)] for c in present]))

    out.append("\n### Headings of labelled objects\n")
    hrows = []
    for c in present:
        m = cls == c
        dev, dev_road = axis_deviation(yaw[m]), axis_deviation(yaw_road[m])
        dev_pi = axis_deviation(yaw[m], math.pi)
        hrows.append([c, int(m.sum()), f"{100 * (dev < 1).mean():.1f}", f"{100 * (dev < 3).mean():.1f}",
                      f"{100 * (dev_pi < 1).mean():.1f}", f"{np.median(dev):.1f}", f"{np.percentile(dev, 90):.1f}",
                      f"{100 * (dev_road < 1).mean():.1f}", f"{100 * (dev_road < 3).mean():.1f}",
                      f"{100 * (dev_road > 10).mean():.1f}"])
    out.append(table(["class", "n", "LiDAR: % < 1° of axis", "% < 3° of axis", "% < 1° of 0/π",
                      "median dev (°)", "p90 dev (°)", "road: % < 1° of axis", "road: % < 3°",
                      "road: % > 10° off axis"], hrows))

    out.append("\n### Ground\n")
    flat = -d["height"]
    per_frame_range = [np.ptp(bottom[frame_of == i]) for i in range(n_frames) if (frame_of == i).sum() >= 2]
    cz = np.concatenate(d["cell_z"]) if d["cell_z"] else np.zeros(1)
    g = [["box bottoms z - h/2 (m): mean ± std", f"{fmt(bottom.mean(), 3)} ± {fmt(bottom.std(), 3)}"],
         ["box bottoms: [min, max] (m)", f"[{fmt(bottom.min())}, {fmt(bottom.max())}]"],
         ["box bottoms: mean per-frame range (m)", fmt(np.mean(per_frame_range), 3)],
         [f"box bottoms within 1 cm of the plane z = {flat:.2f} (%)",
          f"{100 * (np.abs(bottom - flat) < 0.01).mean():.1f}"],
         ["lowest point per 2 m cell, 5-40 m ahead: median, % within 5 cm of the plane",
          f"{fmt(np.median(cz), 3)}, {100 * (np.abs(cz - flat) < 0.05).mean():.1f}"],
         ["median lowest point per 5 m range band: mean per-frame range (m)", fmt(np.mean(d["cell_range"]), 3)]]
    if d["model"]:
        m = np.array(d["model"])
        g += [["ground model 0-60 m ahead: height range mean [min, max] (m)",
               f"{fmt(m[:, 0].mean())} [{fmt(m[:, 0].min())}, {fmt(m[:, 0].max())}]"],
              ["ground model: steepest slope mean [max] (%)", f"{m[:, 1].mean():.1f} [{m[:, 1].max():.1f}]"]]
    else:
        g += [["ground model", "none in the frame (flat plane)"]]
    out.append(table(["quantity", "value"], g))

    out.append("\n### Labelled objects per frame\n")
    pf = {c: np.array([p[c] for p in d["per_frame"]]) for c in CLASSES}
    orows = [[c, f"{pf[c].mean():.2f}", f"{100 * (pf[c] > 0).mean():.0f}", int(pf[c].max()),
              int(round(1000 * pf[c].mean()))] for c in CLASSES]
    dc = np.array(d["dontcare"])
    orows.append(["DontCare", f"{dc.mean():.2f}", f"{100 * (dc > 0).mean():.0f}", int(dc.max()),
                  int(round(1000 * dc.mean()))])
    out.append(table(["class", "mean", "% frames with >= 1", "max", "per 1,000 frames"], orows))

    out.append("\n### LiDAR points per labelled object by distance: n / median / p10\n")
    brows = []
    for c in present:
        r = [c]
        for lo, hi in BANDS:
            m = (cls == c) & (dist >= lo) & (dist < hi)
            r.append(f"{int(m.sum())} / {int(np.median(pts[m]))} / {int(np.percentile(pts[m], 10))}"
                     if m.any() else "0")
        brows.append(r)
    out.append(table(["class"] + [f"{lo}-{hi} m" if hi < math.inf else f"{lo}+ m" for lo, hi in BANDS], brows))
    s = np.array(d["seconds"])
    out.append(f"\n{n_frames} frames, {s.mean():.3f} s per frame (simulate_frame alone; median {np.median(s):.3f} s)")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="train", choices=("train", "val", "test", "raw"))
    args = ap.parse_args()
    start = time.perf_counter()
    d = collect(args.frames, args.seed, args.split)
    print(f"## Simulator statistics: {args.frames} frames, seed {args.seed}, split {args.split}\n")
    print(report(d, args.frames))
    print(f"total {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
