"""Tabulate the Table 5 ablation runs of scripts/table5_ablation.sh (markdown on stdout).

    python scripts/table5_report.py [OUT]      (default runs/table5)

One row per geometry / aggregation setting: parameters, validation OA and mAcc of the best epoch
as mean and spread (half the max - min range) over the seeds that finished, and the seeds.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

ROWS = {"spatial": ("x", "", "", "MAA"), "spatial-normal": ("x", "x", "", "MAA"),
        "spatial-curvature": ("x", "", "x", "MAA"), "all-concat": ("x", "x", "x", "concat"),
        "all-maa": ("x", "x", "x", "MAA")}


def fmt(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {(max(values) - min(values)) / 2:.3f}"


def main(out: Path) -> None:
    print("| spatial | normal | curvature | aggregation | params | val OA | val mAcc | seeds |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for row, marks in ROWS.items():
        runs = sorted(out.glob(f"{row}-s*/metrics.json"))
        if not runs:
            continue
        m = [json.loads(p.read_text()) for p in runs]
        seeds = ", ".join(p.parent.name.rsplit("-s", 1)[1] for p in runs)
        print(f"| {' | '.join(marks)} | {m[0]['params']:,} | {fmt([x['val_oa'] for x in m])} | "
              f"{fmt([x['val_macc'] for x in m])} | {seeds} |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/table5"))
