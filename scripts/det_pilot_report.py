"""Tabulate the pilot runs of scripts/det_pilot.sh (markdown on stdout).

    python scripts/det_pilot_report.py [OUT]

OUT (default runs/pilot) holds one folder per row, ``OUT/<row>/det-sim-s<seed>`` (the layout of
scripts/table7_ablation.sh). Per row and seed: test-split 3D AP_R40 (percent) of Car easy /
moderate / hard, Pedestrian and Cyclist moderate, their mean, the difference of Car moderate and
of the mean to the ``base`` row of the same seed, the validation mean moderate AP per epoch
(``log.csv``) and seconds per training frame. Unfinished rows are listed at the end.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_table7_report", Path(__file__).with_name("table7_report.py"))
table7 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(table7)

#: The rows of scripts/det_pilot.sh, in its order.
ROWS = ("base", "agnostic-proposals", "step-warmup", "stratified", "beta-1-9", "residual", "head-norm-none", "clip10",
        "all")
COLUMNS = tuple(k for k, _ in table7.AP_COLUMNS)


def collect(root: Path) -> tuple[dict[str, dict[int, dict]], list[str]]:
    """Finished runs ``{row: {seed: run}}`` (table7_report's run dicts) and notes on the others."""
    done: dict[str, dict[int, dict]] = {}
    notes: list[str] = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        runs, more = table7.collect(d)
        notes += [f"{d.name}: {n}" for n in more]
        for seeds in runs.values():
            done.setdefault(d.name, {}).update(seeds)
    return done, notes


def val_curve(run: dict) -> str:
    """Validation mean moderate AP per epoch from the run's log.csv (percent, ``/``-separated)."""
    log = table7.read_log(run["path"] / "log.csv")
    key = next((k for k in ("val_mean_3d_moderate", "val_metric") if log and k in log[0]), None)
    return " / ".join(f"{float(r[key]):.1f}" for r in log if r.get(key)) if key else "–"


def report(root: Path) -> str:
    done, notes = collect(root)
    order = [r for r in ROWS if r in done] + sorted(r for r in done if r not in ROWS)
    titles = dict(table7.AP_COLUMNS)
    lines = ["| row | seed | " + " | ".join(titles[k] for k in COLUMNS)
             + " | Δ Car mod. | Δ mean mod. | val mean mod. per epoch | s / frame |",
             "| --- | ---: | " + " | ".join("---:" for _ in COLUMNS) + " | ---: | ---: | --- | ---: |"]
    base = done.get("base", {})
    for row in order:
        for seed, run in sorted(done[row].items()):
            m = run["metrics"]
            ap = [m.get(f"test_{k}") for k in COLUMNS]
            b = base.get(seed, {}).get("metrics", {})
            delta = [f"{m[f'test_{k}'] - b[f'test_{k}']:+.2f}" if row != "base" and f"test_{k}" in b
                     and f"test_{k}" in m else "–" for k in ("car_3d_moderate", "mean_3d_moderate")]
            spf = run["s_per_frame"]
            lines.append(f"| {row} | {seed} | " + " | ".join("–" if v is None else f"{v:.2f}" for v in ap)
                         + f" | {delta[0]} | {delta[1]} | {val_curve(run)} | "
                         + ("–" if spf is None else f"{spf:.3f}") + " |")
    if notes:
        lines += ["", "Not finished: " + "; ".join(notes)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="runs/pilot", type=Path)
    print(report(p.parse_args(argv).out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
