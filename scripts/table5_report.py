"""Tabulate the Table 5 ablation runs of scripts/table5_ablation.sh (markdown on stdout).

    python scripts/table5_report.py [OUT]      (default runs/table5)

One row per geometry / aggregation setting, each run's last epoch scored under the validation
protocol (``protocol.json``): parameters, clean and shifted validation OA as mean ± sample std
over the seeds that finished, and the paired per-seed difference of shifted OA to the full model
(all three branches, MAA) with its 95 % t interval. Runs of a seed share its validation carve-out.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

ROWS = {"spatial": ("x", "", "", "MAA"), "spatial-normal": ("x", "x", "", "MAA"),
        "spatial-curvature": ("x", "", "x", "MAA"), "all-concat": ("x", "x", "x", "concat"),
        "all-maa": ("x", "x", "x", "MAA")}
FULL = "all-maa"
#: two-sided 95 % quantiles of Student's t by degrees of freedom
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def mean_std(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def interval(diffs: list[float]) -> str:
    """Mean paired difference and its 95 % t interval (in OA points x 100)."""
    mean = statistics.mean(diffs) * 100
    if len(diffs) < 2:
        return f"{mean:+.1f}"
    half = T95[len(diffs) - 1] * statistics.stdev(diffs) * 100 / len(diffs) ** 0.5
    return f"{mean:+.1f} [{mean - half:+.1f}, {mean + half:+.1f}]"


def runs(out: Path, row: str) -> dict[str, dict]:
    """seed -> {params, clean, shifted} of the finished runs of ``row``."""
    found = {}
    for path in sorted(out.glob(f"{row}-s*/protocol.json")):
        seed = path.parent.name.rsplit("-s", 1)[1]
        (score,) = json.loads(path.read_text()).values()
        params = json.loads((path.parent / "metrics.json").read_text())["params"]
        found[seed] = {"params": params, "clean": score["clean"]["oa"], "shifted": score["shifted"]["oa"]}
    return found


def main(out: Path) -> None:
    full = runs(out, FULL)
    print("| spatial | normal | curvature | aggregation | params | clean val OA | shifted val OA "
          "| shifted − full (points, 95 % CI) | seeds |")
    print("| --- | --- | --- | --- | ---: | --- | --- | --- | --- |")
    for row, marks in ROWS.items():
        got = runs(out, row)
        if not got:
            continue
        seeds = sorted(got)
        paired = [got[s]["shifted"] - full[s]["shifted"] for s in seeds if s in full]
        diff = "—" if row == FULL else (interval(paired) if paired else "")
        print(f"| {' | '.join(marks)} | {got[seeds[0]]['params']:,} | "
              f"{mean_std([got[s]['clean'] for s in seeds])} | {mean_std([got[s]['shifted'] for s in seeds])} | "
              f"{diff} | {', '.join(seeds)} |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/table5"))
