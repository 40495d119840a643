"""Tabulate the ModelNet10 recipe runs scored under the validation protocol (markdown on stdout).

    python scripts/cls_recipe_report.py [OUT]      (default results/modelnet10)

OUT holds one folder per run, ``OUT/<recipe>-s<seed>``, with ``protocol.json`` (the output of
``scripts/validation_protocol.py --checkpoint RUN/last.pt --json``: the run's last epoch, clean,
the five single shifts and ``shifted``) and, where the run's folder was kept, ``config.yaml`` and
``log.csv``. A run whose folder was not kept has a ``protocol.json`` transcribed from where its
figures were recorded (a key ``recorded`` says where; OA of every column, mAcc of ``shifted``
only, ``training_seconds``). Seed ``S`` carves the validation shapes (``train.seed=S``), so runs
of one seed are scored on the same 399 shapes and differences are paired by seed.

Tables: (1) every run; (2) each recipe, mean ± sample std over its seeds; (3) the paired per-seed
differences of :data:`CONTRASTS` with 95 % Student-t intervals (OA points x 100), and on the four
noise-free single shifts (resample, density, scale, rotate) how many seed-and-shift pairs the first
recipe is ahead on, behind on, level on; (4) where a run folder holds ``votes-<kinds>.json``
(``validation_protocol.py --checkpoint RUN/last.pt --shifted-only --voting 10 --vote-kinds KINDS
--json``), its clean and shifted figures with those test-time votes beside the single pass, and
each vote kind's paired difference to the single pass over the runs that have it.
"""

from __future__ import annotations

import csv
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from table5_report import interval, mean_std  # noqa: E402
from validation_protocol import SINGLE  # noqa: E402

NOISE_FREE = tuple(c for c in SINGLE if c != "jitter")
#: recipe -> what it is (the commands are in docs/results.md)
RECIPES = {"a": "A: first 512 points, scale + translate, shuffle (25 epochs)",
           "b": "B: random 512 of 1,024, + rotation about z within 10 degrees (25 epochs)",
           "c": "C: random 512 of 1,024, no rotation (25 epochs)",
           "d": "D: B + jitter (25 epochs)",
           "b40": "B at 40 epochs", "b60": "B at 60 epochs"}
#: (first, second): the differences first - second, paired by seed
CONTRASTS = (("b40", "b"), ("b60", "b40"), ("b60", "b"), ("d", "b"))


def load(out: Path) -> dict[str, dict[str, dict]]:
    """recipe -> seed -> the run's figures: OA per column (``clean``, SINGLE, ``shifted``),
    ``shifted_std``, ``macc`` (shifted mAcc), ``seconds`` (training), ``source``."""
    found: dict[str, dict[str, dict]] = {}
    for path in sorted(out.glob("*-s*/protocol.json")):
        recipe, seed = path.parent.name.rsplit("-s", 1)
        data = json.loads(path.read_text())
        recorded = data.pop("recorded", None)
        seconds = data.pop("training_seconds", None)
        (row,) = data.values()
        run = {c: row[c]["oa"] for c in SINGLE} | _scores(row)
        run.update(shifted_std=row["shifted_std"]["oa"], source="transcribed" if recorded else "run files")
        log = path.parent / "log.csv"
        if log.exists():
            with log.open() as fh:
                seconds = sum(float(r["seconds"]) for r in csv.DictReader(fh))
        run["seconds"] = seconds
        run["votes"] = {f.stem[len("votes-"):]: _scores(*json.loads(f.read_text()).values())
                        for f in sorted(path.parent.glob("votes-*.json"))}
        found.setdefault(recipe, {})[seed] = run
    return found


def _scores(row: dict) -> dict:
    """Clean OA, shifted OA and shifted mAcc of one classifier's validation_protocol.py row."""
    return {"clean": row["clean"]["oa"], "shifted": row["shifted"]["oa"], "macc": row["shifted"]["macc"]}


def contrast(first: dict[str, dict], second: dict[str, dict]) -> dict | None:
    """Paired differences over the seeds both recipes have: per column, and the count of
    noise-free single-shift pairs ahead / behind / level."""
    seeds = sorted(set(first) & set(second))
    if not seeds:
        return None
    diffs = {c: [first[s][c] - second[s][c] for s in seeds] for c in ("clean", "shifted", "macc", "jitter")}
    pairs = [first[s][c] - second[s][c] for s in seeds for c in NOISE_FREE]
    ahead, behind = sum(d > 1e-9 for d in pairs), sum(d < -1e-9 for d in pairs)
    counts = (ahead, behind, len(pairs) - ahead - behind)
    return {"seeds": seeds, "diffs": diffs, "counts": counts}


def main(out: Path) -> None:
    runs = load(out)
    order = [r for r in RECIPES if r in runs] + sorted(set(runs) - set(RECIPES))
    print("| recipe | seed | clean | " + " | ".join(SINGLE) + " | shifted OA | shifted mAcc "
          "| training s | source |")
    print("| --- | --- |" + " ---: |" * (len(SINGLE) + 4) + " --- |")
    for recipe in order:
        for seed, r in sorted(runs[recipe].items()):
            secs = f"{r['seconds']:,.0f}" if r["seconds"] is not None else ""
            print(f"| {recipe} | {seed} | {r['clean']:.3f} | "
                  + " | ".join(f"{r[c]:.3f}" for c in SINGLE)
                  + f" | {r['shifted']:.3f} ± {r['shifted_std']:.3f} | {r['macc']:.3f} | {secs} | {r['source']} |")
    print("\n| recipe | seeds | clean OA | shifted OA | shifted mAcc |")
    print("| --- | --- | --- | --- | --- |")
    for recipe in order:
        got = runs[recipe]
        seeds = sorted(got)
        cells = [mean_std([got[s][c] for s in seeds]) for c in ("clean", "shifted", "macc")]
        print(f"| {RECIPES.get(recipe, recipe)} | {', '.join(seeds)} | " + " | ".join(cells) + " |")
    print("\n| contrast | seeds | clean | shifted OA | shifted mAcc | jitter | noise-free single shifts "
          "ahead / behind / level |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for a, b in CONTRASTS:
        c = contrast(runs.get(a, {}), runs.get(b, {}))
        if c is None:
            continue
        cells = [interval(c["diffs"][k]) for k in ("clean", "shifted", "macc", "jitter")]
        print(f"| {a} − {b} | {', '.join(c['seeds'])} | " + " | ".join(cells)
              + " | {} / {} / {} |".format(*c["counts"]))
    votes(runs, order)


def votes(runs: dict[str, dict[str, dict]], order: list[str]) -> None:
    """Table (4): test-time votes against the single pass, per run and paired over runs."""
    voted = [(r, s, run) for r in order for s, run in sorted(runs[r].items()) if run["votes"]]
    if not voted:
        return
    print("\n| recipe | seed | votes (10) | clean OA | shifted OA | shifted mAcc |")
    print("| --- | --- | --- | --- | --- | --- |")
    for recipe, seed, run in voted:
        print(f"| {recipe} | {seed} | none | {run['clean']:.3f} | {run['shifted']:.3f} | {run['macc']:.3f} |")
        for kinds, v in run["votes"].items():
            print(f"| {recipe} | {seed} | `{kinds}` | {v['clean']:.3f} | {v['shifted']:.3f} | {v['macc']:.3f} |")
    print("\n| votes (10) − single pass | runs | clean | shifted OA | shifted mAcc |")
    print("| --- | --- | --- | --- | --- |")
    for kinds in sorted({k for _, _, run in voted for k in run["votes"]}):
        have = [run for _, _, run in voted if kinds in run["votes"]]
        cells = [interval([run["votes"][kinds][c] - run[c] for run in have]) for c in ("clean", "shifted", "macc")]
        print(f"| `{kinds}` | {len(have)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "results/modelnet10"))
