"""scripts/cls_recipe_report.py: paired per-seed differences, counts of single shifts ahead / behind
/ level and training seconds against numbers computed by hand on a fake results folder; the
committed results/modelnet10 tables are the ones docs/results.md shows."""

from __future__ import annotations

import importlib.util
import json
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the protocol's single-shift columns (scripts/validation_protocol.py SINGLE)
SINGLE = ("resample", "density", "scale", "rotate", "jitter")


@pytest.fixture(scope="module")
def report():
    spec = importlib.util.spec_from_file_location("_cls_recipe_report", ROOT / "scripts" / "cls_recipe_report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(root: Path, name: str, clean: float, singles: tuple, shifted: float, macc: float,
         seconds: tuple | None = None) -> None:
    """One run folder as validation_protocol.py --json (and the trainer's log.csv) leave it."""
    d = root / name
    d.mkdir(parents=True)
    row = {"clean": {"oa": clean, "macc": clean - 0.05},
           **{c: {"oa": v, "macc": v - 0.05} for c, v in zip(SINGLE, singles)},
           "shifted": {"oa": shifted, "macc": macc}, "shifted_std": {"oa": 0.004, "macc": 0.01}, "seconds": 9.0}
    (d / "protocol.json").write_text(json.dumps({f"{d}/last.pt": row}))
    if seconds:
        lines = ["epoch,lr,train_loss,train_acc,val_oa,val_macc,seconds"]
        lines += [f"{i + 1},0.1,1.0,0.5,0.5,0.5,{s}" for i, s in enumerate(seconds)]
        (d / "log.csv").write_text("\n".join(lines) + "\n")


def test_contrast_against_hand_computed(tmp_path, report):
    _run(tmp_path, "b-s0", 0.950, (0.95, 0.96, 0.94, 0.93, 0.90), 0.920, 0.880, (10.0, 12.5))
    _run(tmp_path, "b-s1", 0.960, (0.95, 0.95, 0.95, 0.95, 0.91), 0.930, 0.890)
    _run(tmp_path, "b40-s0", 0.955, (0.96, 0.96, 0.93, 0.95, 0.92), 0.925, 0.900)
    _run(tmp_path, "b40-s1", 0.970, (0.94, 0.97, 0.95, 0.96, 0.93), 0.950, 0.895)
    _run(tmp_path, "b40-s2", 0.990, (0.99, 0.99, 0.99, 0.99, 0.99), 0.990, 0.990)  # unpaired seed
    runs = report.load(tmp_path)
    assert runs["b"]["0"]["seconds"] == pytest.approx(22.5)
    assert runs["b"]["1"]["seconds"] is None
    assert runs["b40"]["1"]["jitter"] == 0.93 and runs["b40"]["1"]["macc"] == 0.895
    c = report.contrast(runs["b40"], runs["b"])
    assert c["seeds"] == ["0", "1"]
    assert c["diffs"]["shifted"] == pytest.approx([0.005, 0.020])
    assert c["diffs"]["macc"] == pytest.approx([0.020, 0.005])
    # seed 0: +0.01, 0, -0.01, +0.02; seed 1: -0.01, +0.02, 0, +0.01 -> 4 ahead, 2 behind, 2 level
    assert c["counts"] == (4, 2, 2)
    mean, sd = 1.25, statistics.stdev([0.5, 2.0])
    half = 12.706 * sd / 2 ** 0.5
    assert report.interval(c["diffs"]["shifted"]) == f"{mean:+.1f} [{mean - half:+.1f}, {mean + half:+.1f}]"
    assert report.contrast(runs["b40"], {}) is None


def test_votes_against_hand_computed(tmp_path, report, capsys):
    _run(tmp_path, "b-s0", 0.950, (0.95,) * 5, 0.920, 0.880)
    _run(tmp_path, "b40-s0", 0.960, (0.95,) * 5, 0.930, 0.890)
    for name, clean, shifted in (("b-s0", 0.956, 0.930), ("b40-s0", 0.950, 0.950)):
        row = {"clean": {"oa": clean, "macc": 0.0}, "shifted": {"oa": shifted, "macc": 0.5},
               "shifted_std": {"oa": 0.0, "macc": 0.0}}
        (tmp_path / name / "votes-scale.json").write_text(json.dumps({"x": row}))
    runs = report.load(tmp_path)
    assert runs["b40"]["0"]["votes"] == {"scale": {"clean": 0.950, "shifted": 0.950, "macc": 0.5}}
    report.votes(runs, ["b", "b40"])
    out = capsys.readouterr().out
    assert "| b40 | 0 | `scale` | 0.950 | 0.950 | 0.500 |" in out
    # points: clean +0.6, -1.0 (mean -0.2, half-width 12.706 * 1.131 / sqrt 2 = 10.17); shifted +1.0,
    # +2.0 (+1.5 ± 6.35); mAcc -38.0, -39.0 (-38.5 ± 6.35)
    assert "| `scale` | 2 | -0.2 [-10.4, +10.0] | +1.5 [-4.9, +7.9] | -38.5 [-44.9, -32.1] |" in out


def test_committed_tables_are_in_the_docs():
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "cls_recipe_report.py"),
                          str(ROOT / "results" / "modelnet10")], capture_output=True, text=True, check=True).stdout
    docs = (ROOT / "docs" / "results.md").read_text()
    rows = [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| ---")]
    assert len(rows) > 10
    missing = [line for line in rows if line not in docs]
    assert not missing, missing
