"""Tabulate the Table 7 runs of scripts/table7_ablation.sh (markdown on stdout).

    python scripts/table7_report.py [OUT] [--presets P ...] [--analysis] [--json FILE]

OUT (default results/table7, the committed runs) holds one folder per run,
``OUT/<preset>-s<seed>`` (a folder ``OUT/<preset>`` without the suffix, from the older layout,
counts as seed 0). A run counts when its ``metrics.json`` exists; unfinished ones are listed at the
end (epochs done, claims held).

Tables, for every preset of ``--presets`` (default: the rows of table7_ablation.sh) and every other
preset found in OUT, PointRCNN rows first, then single-stage rows (point-ssd):

1. test-split 3D AP_R40 (percent): mean ± sample std over the finished seeds of Car easy /
   moderate / hard, Pedestrian and Cyclist moderate and the mean over the three classes;
   trainable parameters (``metrics.json`` ``params``), the plug-in's own parameters, the extra
   over the detector alone; wall time per run (``wall.txt``) and seconds per training frame:
   the median over epochs of ``log.csv`` ``seconds`` divided by the training frames of an epoch
   (``config.yaml`` ``data.train_size`` rounded down to whole batches of ``train.batch_size``,
   the trainer drops the last partial batch). An epoch's seconds also hold its validation pass
   (``data.val_size`` frames) and, in the first epochs, the simulation of frames not yet cached;
   the median keeps the latter out. ``scripts/det_frame_cost.py`` times the training step alone.
2. the paired per-seed difference to the detector alone of the same family (single-stage rows
   against ``det-sim-ssd``, PointRCNN rows against ``det-sim``): over the seeds both have
   finished, the mean difference and its 95 % Student-t interval ``mean ± t(0.975, n-1) s / √n``
   (``s`` the sample std of the differences; no interval for one seed);
3. the paired per-seed difference between two plug-in rows of one detector that differ in one
   part (:data:`CONTRASTS`: DSE on top of MGE with and without d, d alone against the control,
   alpha, the learned d against the fitted one), where both rows have finished seeds;
4. Car 3D AP_R40 moderate by distance of the box centre (0-20, 20-40, 40+ m; ``metrics.json``
   ``test_car_3d_mod_*``, ground truth outside a band ignored), mean ± std and paired difference;
5. the per-seed values (which seeds each row used), and the source of each: the run's own files,
   or figures transcribed from where they were recorded when the run's folder was not kept
   (``metrics.json`` with a key ``recorded`` that says where; such a run has no ``log.csv``).

With ``--analysis``, also the foreground segmentation AP (threshold-free) of stage 1 and of the
plug-in's DSE by distance, from a re-evaluation of each ``best.pt`` on the test split (minutes per
run on one CPU thread; cached in ``OUT/<run>/analysis.json``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import statistics
from pathlib import Path
from typing import Any

#: The rows of scripts/table7_ablation.sh, in its order.
DEFAULT_PRESETS = ("det-sim", "det-sim-mge", "det-sim-mge-dse-nod", "det-sim-mge-dse-nod-noalpha", "det-sim-mge-dse",
                   "det-sim-mge-dse-learned", "det-sim-ssd", "det-sim-ssd-mge-dse")
#: Every known row, in table order.
ORDER = ("det-sim", "det-sim-mge", "det-sim-mge-dse-nod", "det-sim-mge-dse-nod-noalpha", "det-sim-mge-dse",
         "det-sim-mge-dse-learned", "det-sim-ssd", "det-sim-ssd-mge", "det-sim-ssd-mge-dse-nod",
         "det-sim-ssd-mge-dse-nod-noalpha", "det-sim-ssd-mge-dse", "det-sim-ssd-mge-dse-learned")
_PLUGIN_ROWS = {"": "alone", "-mge": "+ MGE", "-mge-dse-nod": "+ MGE + DSE w/o d",
                "-mge-dse-nod-noalpha": "+ MGE + DSE w/o d, alpha none (control)",
                "-mge-dse": "+ MGE + DSE w/ d", "-mge-dse-learned": "+ MGE + DSE, d learned"}
#: (row suffix, suffix of the row it is paired with, what the difference measures): the parts of
#: the plug-in, each row against the row it adds one thing to (both detectors, where both ran).
CONTRASTS = (("-mge-dse-nod", "-mge", "DSE w/o d on top of MGE"),
             ("-mge-dse", "-mge", "DSE w/ d on top of MGE"),
             ("-mge-dse", "-mge-dse-nod-noalpha", "d (both rows focal loss without alpha)"),
             ("-mge-dse-nod", "-mge-dse-nod-noalpha", "alpha 0.25 (both rows without d)"),
             ("-mge-dse-learned", "-mge-dse", "d learned instead of fitted"))
#: Model name -> the preset of that detector alone (the pairing baseline).
FAMILY_BASE = {"point-ssd": "det-sim-ssd", "pointrcnn": "det-sim"}
_DETECTOR = {"det-sim-ssd": "PointSSD", "det-sim": "PointRCNN"}

#: (metrics.json key without ``test_``, column title) of the AP table and the paired table.
AP_COLUMNS = (("car_3d_easy", "Car easy"), ("car_3d_moderate", "Car mod."), ("car_3d_hard", "Car hard"),
              ("ped_3d_moderate", "Ped. mod."), ("cyc_3d_moderate", "Cyc. mod."),
              ("mean_3d_moderate", "mean mod."))
PAIRED_COLUMNS = (("car_3d_moderate", "Δ Car mod."), ("ped_3d_moderate", "Δ Ped. mod."),
                  ("cyc_3d_moderate", "Δ Cyc. mod."), ("mean_3d_moderate", "Δ mean mod."),
                  ("car_3d_easy", "Δ Car easy"), ("car_3d_hard", "Δ Car hard"))
BANDS = (("car_3d_mod_0_20", "0-20 m"), ("car_3d_mod_20_40", "20-40 m"), ("car_3d_mod_40_inf", "40 m+"))
RANGES = ("0_20", "20_40", "40_inf")

#: Two-sided 95 % quantiles t(0.975, df) of Student's t distribution (a df between two entries
#: takes the smaller df's value, the wider interval); beyond the table the normal 1.960.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
         10: 2.228, 11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110,
         18: 2.101, 19: 2.093, 20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060,
         26: 2.056, 27: 2.052, 28: 2.048, 29: 2.045, 30: 2.042, 40: 2.021, 60: 2.000, 80: 1.990,
         100: 1.984, 120: 1.980}


# ------------------------------------------------------------------------------ statistics


def t_975(df: int) -> float:
    """``t(0.975, df)``, from :data:`T_975`."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df > max(T_975):
        return 1.960
    return T_975[max(k for k in T_975 if k <= df)]


def mean_std(values) -> tuple[float, float | None]:
    """Mean and sample standard deviation (``ddof = 1``; None for one value)."""
    v = [float(x) for x in values]
    if not v:
        raise ValueError("no values")
    return statistics.fmean(v), (statistics.stdev(v) if len(v) > 1 else None)


def paired(row: dict[int, float], base: dict[int, float]) -> dict[str, Any] | None:
    """Paired difference ``row[s] - base[s]`` over the seeds ``s`` both have: ``n``, ``seeds``,
    ``diffs``, ``mean``, ``std`` (sample), ``t``, ``half`` (the 95 % half-width), ``lo`` / ``hi``
    (None for ``n = 1``); None without a common seed."""
    seeds = sorted(set(row) & set(base))
    if not seeds:
        return None
    diffs = [float(row[s]) - float(base[s]) for s in seeds]
    m, sd = mean_std(diffs)
    out = {"n": len(seeds), "seeds": seeds, "diffs": diffs, "mean": m, "std": sd, "t": None, "half": None,
           "lo": None, "hi": None}
    if sd is not None:
        t = t_975(len(seeds) - 1)
        half = t * sd / math.sqrt(len(seeds))
        out.update(t=t, half=half, lo=m - half, hi=m + half)
    return out


def fmt_mean_std(values, digits: int = 2) -> str:
    if not values:
        return "–"
    m, sd = mean_std(values)
    return f"{m:.{digits}f}" if sd is None else f"{m:.{digits}f} ± {sd:.{digits}f}"


def fmt_paired(p: dict | None, digits: int = 2) -> str:
    if p is None:
        return "–"
    if p["lo"] is None:
        return f"{p['mean']:+.{digits}f} (1 seed)"
    return f"{p['mean']:+.{digits}f} [{p['lo']:+.{digits}f}, {p['hi']:+.{digits}f}]"


# ------------------------------------------------------------------------------ run folders

_RUN = re.compile(r"^(?P<preset>.+)-s(?P<seed>\d+)$")


def _read_yaml(path: Path) -> dict:
    import yaml

    if not path.is_file():
        return {}
    return yaml.safe_load(path.read_text()) or {}


def read_log(path: Path) -> list[dict[str, str]]:
    """The rows of a run's ``log.csv`` (empty when absent)."""
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def frames_per_epoch(cfg: dict) -> int | None:
    """Training frames of one epoch: ``data.train_size`` in whole batches (``drop_last``); None when
    the config does not give the size (e.g. a KITTI split)."""
    size, batch = (cfg.get("data") or {}).get("train_size"), (cfg.get("train") or {}).get("batch_size")
    if size is None or not batch:
        return None
    return int(size) // int(batch) * int(batch)


def seconds_per_frame(log: list[dict[str, str]], frames: int | None) -> float | None:
    """Median over epochs of the epoch's seconds, divided by ``frames``."""
    secs = [float(r["seconds"]) for r in log if r.get("seconds") not in (None, "")]
    if not secs or not frames:
        return None
    return statistics.median(secs) / frames


def read_wall(path: Path) -> float | None:
    """Seconds in ``wall.txt`` (its first line), None when absent or unreadable."""
    try:
        return float(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _run(path: Path, seed: int) -> dict[str, Any]:
    cfg = _read_yaml(path / "config.yaml")
    log = read_log(path / "log.csv")
    frames = frames_per_epoch(cfg)
    return {"seed": seed, "path": path, "metrics": json.loads((path / "metrics.json").read_text()),
            "config": cfg, "frames_per_epoch": frames, "s_per_frame": seconds_per_frame(log, frames),
            "wall": read_wall(path / "wall.txt"), "epochs_logged": len(log)}


def collect(root: Path) -> tuple[dict[str, dict[int, dict]], list[str]]:
    """Finished runs ``{preset: {seed: run}}`` and notes on the unfinished ones."""
    done: dict[str, dict[int, dict]] = {}
    notes: list[str] = []
    legacy = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        if d.name.endswith(".claim"):
            owner = (d / "owner").read_text().strip() if (d / "owner").is_file() else "?"
            state = "FAILED, " if (d / "failed").exists() else ""
            notes.append(f"`{d.name[:-6]}`: claimed ({state}{owner})")
            continue
        m = _RUN.match(d.name)
        preset, seed = (m["preset"], int(m["seed"])) if m else (d.name, None)
        if not (d / "metrics.json").is_file():
            log, cfg = read_log(d / "log.csv"), _read_yaml(d / "config.yaml")
            if log or cfg:
                total = (cfg.get("train") or {}).get("epochs", "?")
                notes.append(f"`{d.name}`: not finished, {len(log)} / {total} epochs logged")
            continue
        if seed is None:
            legacy.append((preset, d))
        else:
            done.setdefault(preset, {})[seed] = _run(d, seed)
    for preset, d in legacy:  # OUT/<preset> of the older layout: seed 0 unless OUT/<preset>-s0 exists
        seed = int((_read_yaml(d / "config.yaml").get("train") or {}).get("seed", 0))
        if seed not in done.get(preset, {}):
            done.setdefault(preset, {})[seed] = _run(d, seed)
    return done, notes


def family_base(preset: str, runs: dict[int, dict] | None = None) -> str:
    """The detector-alone preset of ``preset``'s detector (from its config's model name)."""
    for r in (runs or {}).values():
        name = (r["config"].get("model") or {}).get("name")
        if name in FAMILY_BASE:
            return FAMILY_BASE[name]
    return "det-sim-ssd" if preset.startswith("det-sim-ssd") else "det-sim"


def row_label(preset: str) -> str:
    for base in ("det-sim-ssd", "det-sim"):
        if preset.startswith(base) and preset[len(base):] in _PLUGIN_ROWS:
            tail = _PLUGIN_ROWS[preset[len(base):]]
            return f"{_DETECTOR[base]} {tail}" if tail == "alone" else tail
    return preset


def ordered(presets) -> list[str]:
    known = [p for p in ORDER if p in presets]
    return known + sorted(p for p in presets if p not in ORDER)


def _plugin_params(cfg: dict) -> int | None:
    """Trainable parameters of the run's plug-in (built from its config's model section)."""
    try:
        import torch

        from pointenet.models import create_model

        torch.manual_seed(0)
        model = create_model(**cfg["model"])
        plugin = getattr(model, "plugin", None)
        return 0 if plugin is None else sum(p.numel() for p in plugin.parameters() if p.requires_grad)
    except Exception:  # noqa: BLE001 -- a report column, not worth failing the report over
        return None


# ------------------------------------------------------------------------------ the report


def summarise(done: dict[str, dict[int, dict]], presets) -> dict[str, dict[str, Any]]:
    """Per preset: seeds, mean / std of every AP column and band, paired differences, costs."""
    out: dict[str, dict[str, Any]] = {}
    plugin_cache: dict[str, int | None] = {}
    for p in ordered(set(presets) | set(done)):
        runs = done.get(p, {})
        base = family_base(p, runs)
        s: dict[str, Any] = {"preset": p, "label": row_label(p), "base": base, "seeds": sorted(runs)}
        out[p] = s
        if not runs:
            continue
        val = lambda key, rs=runs: {sd: float(r["metrics"][f"test_{key}"]) for sd, r in rs.items()  # noqa: E731
                                    if f"test_{key}" in r["metrics"]}
        base_runs = done.get(base, {})
        bval = lambda key: {sd: float(r["metrics"][f"test_{key}"]) for sd, r in base_runs.items()  # noqa: E731
                            if f"test_{key}" in r["metrics"]}
        for key, _ in AP_COLUMNS + BANDS:
            v = val(key)
            s[key] = {"values": v, "mean": mean_std(v.values())[0] if v else None,
                      "std": mean_std(v.values())[1] if v else None,
                      "paired": paired(v, bval(key)) if p != base and base_runs else None}
        first = runs[min(runs)]
        s["params"] = first["metrics"].get("params")
        bparams = next(iter(base_runs.values()))["metrics"].get("params") if base_runs else None
        s["extra_params"] = s["params"] - bparams if s["params"] is not None and bparams is not None else None
        if p not in plugin_cache:
            plugin_cache[p] = _plugin_params(first["config"]) if first["config"].get("model") else None
        s["plugin_params"] = plugin_cache[p]
        s["wall"] = {sd: r["wall"] for sd, r in runs.items() if r["wall"] is not None}
        s["s_per_frame"] = {sd: r["s_per_frame"] for sd, r in runs.items() if r["s_per_frame"] is not None}
        s["frames_per_epoch"] = sorted({r["frames_per_epoch"] for r in runs.values() if r["frames_per_epoch"]})
        s["best_epoch"] = {sd: r["metrics"].get("best_epoch") for sd, r in runs.items()}
        s["epochs"] = {sd: r["metrics"].get("epochs") for sd, r in runs.items()}
    add_contrasts(out)
    return out


def add_contrasts(summ: dict[str, dict[str, Any]]) -> None:
    """Put under ``summ[row]["contrasts"]`` the paired differences of :data:`CONTRASTS` whose two
    rows both have finished seeds: ``{"vs", "what", <AP key>: paired(...)}`` for every
    :data:`PAIRED_COLUMNS` key."""
    for base in FAMILY_BASE.values():
        for row_tail, vs_tail, what in CONTRASTS:
            row, vs = summ.get(base + row_tail), summ.get(base + vs_tail)
            if not (row and vs and row["seeds"] and vs["seeds"]):
                continue
            diff = {k: paired(row[k]["values"], vs[k]["values"]) for k, _ in PAIRED_COLUMNS}
            row.setdefault("contrasts", []).append({"vs": vs["preset"], "what": what, **diff})


def _budget(r: dict) -> tuple:
    d, t = r["config"].get("data") or {}, r["config"].get("train") or {}
    return (t.get("epochs"), d.get("train_size"), d.get("val_size"), d.get("test_size"), t.get("batch_size"),
            d.get("num_points"))


def _seeds(s: dict) -> str:
    return ",".join(map(str, s["seeds"])) or "–"


def _num(x, fmt: str = "{:,}") -> str:
    return "?" if x is None else fmt.format(x)


def _paired_line(label: str, row: str, vs: str, pairs: list) -> str:
    """A table line of paired differences ``row - vs``: one ``paired`` result (or None) per column."""
    seeds = ",".join(map(str, pairs[0]["seeds"])) if pairs[0] else "none"
    return f"| {label} | `{row}` | `{vs}` | {seeds} | " + " | ".join(fmt_paired(x) for x in pairs) + " |"


def report(root: Path, presets=DEFAULT_PRESETS, analysis_tables: bool = False) -> tuple[str, dict]:
    """The markdown report of the runs under ``root`` and the summary it was made from."""
    done, notes = collect(root)
    summ = summarise(done, presets)
    lines: list[str] = []
    say = lines.append
    budgets = {}
    for p, runs in done.items():
        for sd, r in runs.items():
            budgets.setdefault(_budget(r), []).append(f"{p}-s{sd}")
    say(f"Table 7 runs in `{root}`; test split, 3D AP_R40 in percent, mean ± sample std over the "
        f"finished seeds (column *seeds*).\n")
    for b, names in sorted(budgets.items(), key=lambda kv: -len(kv[1])):
        say(f"- budget: epochs {b[0]}, train / val / test frames {b[1]} / {b[2]} / {b[3]}, batch {b[4]}, "
            f"{b[5]} points per frame: {len(names)} runs")
    if len(budgets) > 1:
        say("- **the runs do not share one budget**: compare rows of the same budget only")
    say("")
    say("| row | preset | seeds | " + " | ".join(t for _, t in AP_COLUMNS)
        + " | params | plug-in | extra | wall / run (s) | s / training frame |")
    say("| --- | --- | --- | " + " | ".join("---:" for _ in AP_COLUMNS) + " | ---: | ---: | ---: | ---: | ---: |")
    for p, s in summ.items():
        if not s["seeds"]:
            say(f"| {s['label']} | `{p}` | – | not finished |" + " – |" * (len(AP_COLUMNS) + 4))
            continue
        aps = " | ".join(fmt_mean_std(list(s[k]["values"].values())) for k, _ in AP_COLUMNS)
        say(f"| {s['label']} | `{p}` | {_seeds(s)} | {aps} | {_num(s['params'])} | {_num(s['plugin_params'])} | "
            f"{_num(s['extra_params'], '{:+,}')} | {fmt_mean_std(list(s['wall'].values()), 0)} | "
            f"{fmt_mean_std(list(s['s_per_frame'].values()), 3)} |")
    fpe = sorted({f for s in summ.values() for f in s.get("frames_per_epoch", [])})
    say(f"\ns / training frame: median epoch seconds (training + validation pass) / training frames per "
        f"epoch ({', '.join(map(str, fpe)) or '?'}); wall: the whole run (frames simulation, training, test).\n")

    say("Paired per-seed difference to the detector alone of the same detector (row minus "
        "`det-sim-ssd` for PointSSD rows, minus `det-sim` for PointRCNN rows), over the seeds both "
        "finished: mean [95 % Student-t interval], AP points:\n")
    say("| row | preset | vs | seeds paired | " + " | ".join(t for _, t in PAIRED_COLUMNS) + " |")
    say("| --- | --- | --- | --- | " + " | ".join("---:" for _ in PAIRED_COLUMNS) + " |")
    for p, s in summ.items():
        if p == s["base"] or not s["seeds"]:
            continue
        say(_paired_line(s["label"], p, s["base"], [s[k]["paired"] for k, _ in PAIRED_COLUMNS]))

    contrasted = [(p, c) for p, s in summ.items() for c in s.get("contrasts", [])]
    if contrasted:
        say("\nPaired per-seed difference between plug-in rows that differ in one part (row minus vs), "
            "mean [95 % Student-t interval], AP points:\n")
        say("| part | row | vs | seeds paired | " + " | ".join(t for _, t in PAIRED_COLUMNS) + " |")
        say("| --- | --- | --- | --- | " + " | ".join("---:" for _ in PAIRED_COLUMNS) + " |")
        for p, c in contrasted:
            say(_paired_line(c["what"], p, c["vs"], [c[k] for k, _ in PAIRED_COLUMNS]))

    say("\nCar 3D AP_R40 moderate by distance of the box centre (ground truth outside the band ignored), "
        "mean ± std, then the paired difference to the detector alone [95 % interval]:\n")
    titles = [t for _, t in BANDS] + [f"Δ {t}" for _, t in BANDS]
    say("| row | preset | seeds | " + " | ".join(titles) + " |")
    say("| --- | --- | --- | " + " | ".join("---:" for _ in BANDS * 2) + " |")
    for p, s in summ.items():
        if not s["seeds"]:
            continue
        cells = [fmt_mean_std(list(s[k]["values"].values())) for k, _ in BANDS]
        cells += ["–" if p == s["base"] else fmt_paired(s[k]["paired"]) for k, _ in BANDS]
        say(f"| {s['label']} | `{p}` | {_seeds(s)} | " + " | ".join(cells) + " |")

    say("\nPer seed (Car / Ped. / Cyc. 3D AP_R40 moderate, best epoch / epochs, s / training frame, wall s; "
        "source: the run's own files, or figures transcribed where its folder was not kept):\n")
    say("| preset | seed | Car mod. | Ped. mod. | Cyc. mod. | best / epochs | s / frame | wall (s) | source |")
    say("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    recorded = []
    for p, s in summ.items():
        for sd in s["seeds"]:
            r = done[p][sd]
            m = r["metrics"]
            ap = " | ".join(_num(m.get(f"test_{k}"), "{:.2f}") for k in ("car_3d_moderate", "ped_3d_moderate",
                                                                           "cyc_3d_moderate"))
            source = "run" if "recorded" not in m else f"transcribed ({len(recorded) + 1})"
            if "recorded" in m:
                recorded.append(f"`{p}-s{sd}`: {m['recorded']}")
            say(f"| `{p}` | {sd} | {ap} | {m.get('best_epoch', '?')} / {m.get('epochs', '?')} | "
                f"{_num(r['s_per_frame'], '{:.3f}')} | {_num(r['wall'], '{:.0f}')} | {source} |")
    for i, text in enumerate(recorded, 1):
        say(f"\n({i}) {text}")

    if analysis_tables:
        say("\nForeground segmentation AP (threshold-free; test split re-evaluated, mean over seeds) by "
            "distance:\n")
        say("| row | preset | seeds | stage-1 AP 0-20 | 20-40 | 40+ | DSE AP 0-20 | 20-40 | 40+ |")
        say("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        for p, s in summ.items():
            if not s["seeds"]:
                continue
            an = [analysis(done[p][sd]["path"]) for sd in s["seeds"]]
            s["analysis"] = an
            say(f"| {s['label']} | `{p}` | {_seeds(s)} | {_by_range(an, 'seg_ap_by_range')} | "
                f"{_by_range(an, 'dse_ap_by_range')} |")
    if notes:
        say("\nNot finished:\n")
        lines.extend(f"- {n}" for n in notes)
    return "\n".join(lines) + "\n", summ


# ------------------------------------------------------------- re-evaluation (--analysis)


def _by_range(an: list[dict], key: str) -> str:
    """Mean over seeds of ``an[i][key][range]`` for each range, as three table cells (dashes when
    the runs have no such entry, e.g. no DSE)."""
    if not an or not an[0].get(key):
        return "– | – | –"
    return " | ".join(f"{statistics.fmean(a[key][k] for a in an):.3f}" for k in RANGES)


def analysis(run: Path) -> dict:
    """Extended test-split metrics of ``run/best.pt`` (cached in ``run/analysis.json``)."""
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
    frames = cfg["data"].get("cache")
    if not frames or not Path(frames).is_dir():  # the run's frame cache, else OUT/cache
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


def _jsonable(summ: dict) -> dict:
    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return str(x) if isinstance(x, Path) else x
    return clean(summ)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default="results/table7",
                    help="the runs folder (default results/table7)")
    ap.add_argument("--presets", nargs="+", default=list(DEFAULT_PRESETS),
                    help="rows to show even when not finished (others found in OUT are shown too)")
    ap.add_argument("--analysis", action="store_true",
                    help="also re-evaluate every best.pt for the segmentation AP by distance (slow)")
    ap.add_argument("--json", metavar="FILE", help="also write the summary (every number above) as JSON")
    args = ap.parse_args(argv)
    text, summ = report(Path(args.out), args.presets, args.analysis)
    print(text, end="")
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable(summ), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
