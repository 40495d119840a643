"""The Table 7 scripts: scripts/table7_report.py's statistics (mean, sample std, paired per-seed
difference to the detector alone, 95 % Student-t interval, seconds per training frame) against
numbers computed by hand on a fake runs folder shaped as the trainer writes it;
scripts/table7_ablation.sh's claims (two copies share the work, each run trained once);
scripts/det_frame_cost.py's table for two presets at one step; scripts/det_recall.py and
scripts/det_inference_sweep.py on oracle detectors."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import statistics
import subprocess
from pathlib import Path

import pytest
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def report():
    return _script("table7_report")


# ------------------------------------------------------------------- a fake runs folder


def _write_run(root: Path, preset: str, seed: int, car_mod: float, *, seconds=(30.0, 10.0, 12.0),
               train_size: int = 21, batch: int = 2, params: int = 1000, wall: int | None = 100,
               bands=(0.0, 0.0, 0.0), finished: bool = True) -> Path:
    """One run folder as ``Trainer.fit`` / ``finish`` and table7_ablation.sh leave it: config.yaml
    (the resolved config), log.csv (the trainer's columns), metrics.json (its keys), wall.txt."""
    from pointenet.models import load_preset
    from pointenet.tasks import detection as T

    d = root / f"{preset}-s{seed}"
    d.mkdir(parents=True)
    cfg = load_preset(preset)
    cfg["model"].update(classes=["Car", "Pedestrian", "Cyclist"], num_points=4096)
    cfg["data"].update(train_size=train_size, cache=str(root / "cache"))
    cfg["train"].update(seed=seed, batch_size=batch, epochs=len(seconds))
    (d / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    fields = ["epoch", "lr", "train_loss", "train_acc"] + [f"val_{m}" for m in T.LOG_METRICS] + ["seconds"]
    with (d / "log.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields)
        for e, s in enumerate(seconds, 1):
            w.writerow([e, 0.003, 1.0 / e, 0.9] + [0.0] * len(T.LOG_METRICS) + [s])
    if not finished:
        return d
    values = {m: 0.0 for m in T.LOG_METRICS}
    values.update(car_3d_moderate=car_mod, car_3d_easy=car_mod + 5, car_3d_hard=car_mod - 5,
                  ped_3d_moderate=car_mod / 2, cyc_3d_moderate=car_mod / 4,
                  mean_3d_moderate=(car_mod + car_mod / 2 + car_mod / 4) / 3, dse_iou=-1.0,
                  car_3d_mod_0_20=bands[0], car_3d_mod_20_40=bands[1], car_3d_mod_40_inf=bands[2])
    metrics = {"task": "detection", "best_epoch": len(seconds), "epochs": len(seconds),
               **{f"val_{k}": v for k, v in values.items()}, "params": params,
               **{f"test_{k}": v for k, v in values.items()}}
    (d / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if wall is not None:
        (d / "wall.txt").write_text(f"{wall}\n")
    return d


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """PointSSD alone (seeds 0-2), + MGE + DSE (seeds 0-2), + MGE (seeds 0 and 2: seed 1 missing),
    the control (seed 1 only); PointRCNN alone and + MGE + DSE (seeds 0, 1); an unfinished run and
    a claim."""
    root = tmp_path_factory.mktemp("table7")
    for s, v in enumerate((10.0, 12.0, 14.0)):
        _write_run(root, "det-sim-ssd", s, v, params=1000, wall=100 + 10 * s, bands=(20 + s, 10, 2 * s))
    for s, v in enumerate((11.0, 15.0, 16.0)):
        _write_run(root, "det-sim-ssd-mge-dse", s, v, params=1300, seconds=(40.0, 20.0, 14.0),
                   bands=(21 + 3 * s, 13 - s, 0))
    _write_run(root, "det-sim-ssd-mge", 0, 13.0, params=1200)
    _write_run(root, "det-sim-ssd-mge", 2, 18.0, params=1200, wall=None)
    _write_run(root, "det-sim-ssd-mge-dse-nod-noalpha", 1, 20.0)
    _write_run(root, "det-sim", 0, 30.0, params=2000)
    _write_run(root, "det-sim", 1, 34.0, params=2000)
    _write_run(root, "det-sim-mge-dse", 0, 31.0, params=2400)
    _write_run(root, "det-sim-mge-dse", 1, 37.0, params=2400)
    _write_run(root, "det-sim-ssd-mge-dse-learned", 0, 0.0, seconds=(5.0, 5.0), finished=False)
    (root / "det-sim-ssd-mge-dse-nod-s0.claim").mkdir()
    (root / "det-sim-ssd-mge-dse-nod-s0.claim" / "owner").write_text("host h pid 123 since then\n")
    return root


# ------------------------------------------------------------------------ the statistics


def test_t_quantiles(report):
    assert report.t_975(1) == 12.706 and report.t_975(2) == 4.303 and report.t_975(4) == 2.776
    assert report.t_975(35) == 2.042  # between entries: the smaller df's (wider) value
    assert report.t_975(10_000) == 1.960
    with pytest.raises(ValueError):
        report.t_975(0)


def test_paired_difference_by_hand(report):
    p = report.paired({0: 11.0, 1: 15.0, 2: 16.0}, {0: 10.0, 1: 12.0, 2: 14.0})
    # differences 1, 3, 2: mean 2, sample std 1, half-width 4.303 * 1 / sqrt(3)
    assert p["n"] == 3 and p["seeds"] == [0, 1, 2] and p["diffs"] == [1.0, 3.0, 2.0]
    assert p["mean"] == pytest.approx(2.0) and p["std"] == pytest.approx(1.0)
    assert p["t"] == 4.303 and p["half"] == pytest.approx(2.484338, abs=1e-6)  # 4.303 / 1.7320508
    assert p["lo"] == pytest.approx(-0.484338, abs=1e-6) and p["hi"] == pytest.approx(4.484338, abs=1e-6)
    # a seed missing on either side is left out of the pairing
    q = report.paired({0: 13.0, 2: 18.0}, {0: 10.0, 1: 12.0, 2: 14.0})
    assert q["seeds"] == [0, 2] and q["diffs"] == [3.0, 4.0] and q["mean"] == pytest.approx(3.5)
    assert q["std"] == pytest.approx(math.sqrt(0.5)) and q["half"] == pytest.approx(12.706 * 0.5)
    one = report.paired({1: 20.0}, {0: 10.0, 1: 12.0})
    assert one["n"] == 1 and one["mean"] == 8.0 and one["std"] is None and one["lo"] is None
    assert report.paired({3: 1.0}, {0: 1.0}) is None
    assert report.fmt_paired(p) == "+2.00 [-0.48, +4.48]" and report.fmt_paired(one) == "+8.00 (1 seed)"
    assert report.fmt_paired(None) == "–"


def test_mean_std_and_frame_seconds(report):
    m, s = report.mean_std([11.0, 15.0, 16.0])
    assert m == pytest.approx(14.0) and s == pytest.approx(math.sqrt(7))  # ((-3)^2 + 1 + 2^2) / 2 = 7
    assert report.mean_std([3.0]) == (3.0, None)
    assert report.fmt_mean_std([11.0, 15.0, 16.0]) == "14.00 ± 2.65" and report.fmt_mean_std([]) == "–"
    # 21 training frames in batches of 2: the trainer drops the last partial batch -> 20 a epoch
    assert report.frames_per_epoch({"data": {"train_size": 21}, "train": {"batch_size": 2}}) == 20
    assert report.frames_per_epoch({"data": {}, "train": {"batch_size": 2}}) is None
    log = [{"seconds": "30.0"}, {"seconds": "10.0"}, {"seconds": "12.0"}]
    assert report.seconds_per_frame(log, 20) == pytest.approx(12.0 / 20)  # the median epoch


def test_report_on_a_runs_folder(report, runs):
    done, notes = report.collect(runs)
    assert sorted(done["det-sim-ssd-mge"]) == [0, 2] and "det-sim-ssd-mge-dse-learned" not in done
    summ = report.summarise(done, report.DEFAULT_PRESETS)
    ssd, full, mge = summ["det-sim-ssd"], summ["det-sim-ssd-mge-dse"], summ["det-sim-ssd-mge"]
    assert ssd["base"] == full["base"] == "det-sim-ssd" and summ["det-sim-mge-dse"]["base"] == "det-sim"
    car = full["car_3d_moderate"]
    assert car["mean"] == pytest.approx(14.0) and car["std"] == pytest.approx(math.sqrt(7))
    assert car["paired"]["mean"] == pytest.approx(2.0) and car["paired"]["std"] == pytest.approx(1.0)
    assert car["paired"]["lo"] == pytest.approx(2 - 4.303 / math.sqrt(3))
    # Pedestrian = Car / 2 in the fake runs: differences 0.5, 1.5, 1
    assert full["ped_3d_moderate"]["paired"]["mean"] == pytest.approx(1.0)
    assert full["ped_3d_moderate"]["paired"]["half"] == pytest.approx(4.303 * 0.5 / math.sqrt(3))
    assert ssd["car_3d_moderate"]["paired"] is None  # the baseline is not paired with itself
    # seed 1 of + MGE is missing: paired over seeds 0 and 2 only
    assert mge["seeds"] == [0, 2] and mge["car_3d_moderate"]["paired"]["seeds"] == [0, 2]
    assert mge["car_3d_moderate"]["paired"]["mean"] == pytest.approx(3.5)
    assert mge["car_3d_moderate"]["paired"]["half"] == pytest.approx(12.706 * math.sqrt(0.5) / math.sqrt(2))
    # the PointRCNN rows pair with det-sim: 31 - 30, 37 - 34
    rc = summ["det-sim-mge-dse"]["car_3d_moderate"]["paired"]
    assert rc["diffs"] == [1.0, 3.0] and rc["half"] == pytest.approx(12.706 * math.sqrt(2) / math.sqrt(2))
    # distance bands: 0-20 m 21, 24, 27 against 20, 21, 22 -> differences 1, 3, 5
    band = full["car_3d_mod_0_20"]
    assert band["mean"] == pytest.approx(24.0) and band["paired"]["mean"] == pytest.approx(3.0)
    assert band["paired"]["std"] == pytest.approx(2.0)
    # costs: median epoch seconds / 20 training frames; wall from wall.txt; extra parameters
    assert ssd["s_per_frame"] == {s: pytest.approx(12.0 / 20) for s in (0, 1, 2)}
    assert full["s_per_frame"][0] == pytest.approx(20.0 / 20)
    assert ssd["wall"] == {0: 100.0, 1: 110.0, 2: 120.0} and mge["wall"] == {0: 100.0}
    assert full["extra_params"] == 300 and summ["det-sim-mge-dse"]["extra_params"] == 400
    assert ssd["plugin_params"] == 0 and full["plugin_params"] > 0
    assert any("det-sim-ssd-mge-dse-learned-s0" in n and "2 / 2 epochs" in n for n in notes)
    assert any("det-sim-ssd-mge-dse-nod-s0" in n and "pid 123" in n for n in notes)


def test_contrasts_pair_the_rows_that_differ_in_one_part(report, runs, capsys):
    summ = report.summarise(report.collect(runs)[0], report.DEFAULT_PRESETS)
    full = {c["vs"]: c for c in summ["det-sim-ssd-mge-dse"]["contrasts"]}
    # DSE on top of MGE: 11, 15, 16 against + MGE's 13 (seed 0) and 18 (seed 2) -> -2, -2
    dse = full["det-sim-ssd-mge"]["car_3d_moderate"]
    assert dse["seeds"] == [0, 2] and dse["diffs"] == [-2.0, -2.0] and dse["half"] == pytest.approx(0.0)
    assert full["det-sim-ssd-mge"]["ped_3d_moderate"]["diffs"] == [-1.0, -1.0]  # Pedestrian = Car / 2
    # d: against the control's one seed (1: 20) -> 15 - 20
    d = full["det-sim-ssd-mge-dse-nod-noalpha"]
    assert d["what"].startswith("d ") and d["car_3d_moderate"]["diffs"] == [-5.0]
    assert d["car_3d_moderate"]["lo"] is None
    # no contrast where one side has no run (w/o d, learned d) or across detectors
    assert "contrasts" not in summ["det-sim-ssd-mge"] and "contrasts" not in summ["det-sim-mge-dse"]
    assert report.main([str(runs)]) == 0
    text = capsys.readouterr().out
    assert ("| DSE w/ d on top of MGE | `det-sim-ssd-mge-dse` | `det-sim-ssd-mge` | 0,2 | -2.00 [-2.00, -2.00] |"
            in text)
    assert "| `det-sim-ssd-mge-dse` | `det-sim-ssd-mge-dse-nod-noalpha` | 1 | -5.00 (1 seed) |" in text


def test_report_markdown(report, runs, capsys, tmp_path):
    assert report.main([str(runs), "--json", str(tmp_path / "t7.json")]) == 0
    text = capsys.readouterr().out
    lines = {ln.split(" | ")[1]: ln for ln in text.splitlines() if ln.startswith("| ") and " | `" in ln}
    full = next(ln for ln in text.splitlines() if ln.startswith("| + MGE + DSE w/ d | `det-sim-ssd-mge-dse` | 0,1,2"))
    assert "14.00 ± 2.65" in full and "0.600 ±" not in full and "1,300" in full and "+300" in full
    assert "| PointSSD alone | `det-sim-ssd` | 0,1,2 | 17.00 ± 2.00 | 12.00 ± 2.00 | 7.00 ± 2.00 |" in text
    assert "0.600 ± 0.000" in text and "110 ± 10" in text  # s / training frame, wall
    # the paired table: + MGE + DSE vs det-sim-ssd over seeds 0-2, Car moderate +2 [-0.48, +4.48]
    assert "| `det-sim-ssd-mge-dse` | `det-sim-ssd` | 0,1,2 | +2.00 [-0.48, +4.48] |" in text
    assert "| `det-sim-ssd-mge` | `det-sim-ssd` | 0,2 | +3.50 [-2.85, +9.85] |" in text
    assert "| `det-sim-ssd-mge-dse-nod-noalpha` | `det-sim-ssd` | 1 | +8.00 (1 seed) |" in text
    assert "| `det-sim-mge-dse` | `det-sim` | 0,1 | +2.00 [-10.71, +14.71] |" in text
    assert "not finished" in lines["`det-sim-mge-dse-nod`"]  # a row of the default list, no run yet
    assert "+3.00 [-1.97, +7.97]" in text  # the 0-20 m band: 3 ± 4.303 * 2 / sqrt(3)
    assert "Not finished" in text and "`det-sim-ssd-mge-dse-learned-s0`: not finished, 2 / 2 epochs" in text
    saved = json.loads((tmp_path / "t7.json").read_text())
    assert saved["det-sim-ssd-mge"]["car_3d_moderate"]["paired"]["seeds"] == [0, 2]



def test_report_marks_transcribed_runs_and_pairs_them(report, tmp_path, capsys):
    """A run whose figures were transcribed (``metrics.json`` key ``recorded``, no ``log.csv``) counts
    in the tables like any other and is marked, with its source, in the per-seed table."""
    _write_run(tmp_path, "det-sim", 0, 10.0)
    plug = _write_run(tmp_path, "det-sim-mge-dse", 0, 13.0)
    (plug / "log.csv").unlink()
    metrics = json.loads((plug / "metrics.json").read_text())
    (plug / "metrics.json").write_text(json.dumps({**metrics, "recorded": "from a table, commit abc"}))
    assert report.main([str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "| `det-sim-mge-dse` | `det-sim` | 0 | +3.00 (1 seed) |" in text
    assert "| `det-sim` | 0 | 10.00 | 5.00 | 2.50 | 3 / 3 | 0.600 | 100 | run |" in text
    assert "| `det-sim-mge-dse` | 0 | 13.00 | 6.50 | 3.25 | 3 / 3 | ? | 100 | transcribed (1) |" in text
    assert "(1) `det-sim-mge-dse-s0`: from a table, commit abc" in text


def test_report_of_an_empty_folder(report, tmp_path, capsys):
    assert report.main([str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert text.count("not finished") == len(report.DEFAULT_PRESETS)


# --------------------------------------------------------------- table7_ablation.sh claims

STUB = """#!/usr/bin/env bash
out=""; args=("$@")
for ((i = 0; i < $#; i++)); do [ "${args[$i]}" = --out ] && out=${args[$((i + 1))]}; done
echo "$*" >> "$(dirname "$out")/calls.txt"
sleep 0.2
case "$*" in *--preset\\ broken*) exit 3;; esac
mkdir -p "$out" && echo '{}' > "$out/metrics.json"
"""


def test_two_copies_of_the_ablation_share_the_runs(tmp_path):
    stub = tmp_path / "pointenet"
    stub.write_text(STUB)
    stub.chmod(0o755)
    out = tmp_path / "out"
    env = dict(os.environ, POINTENET=str(stub))
    cmd = ["bash", str(SCRIPTS / "table7_ablation.sh"), str(out), "", "0 1", "a b broken c", "train.epochs=7",
           "data.train_size=9"]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for _ in range(2)]
    logs = [p.communicate(timeout=60)[0] for p in procs]
    assert sorted(p.returncode for p in procs) in ([0, 1], [1, 1]), logs  # the broken run fails in one copy
    calls = (out / "calls.txt").read_text().splitlines()
    runs = sorted(c.split("--out ")[1].split()[0] for c in calls)
    want = sorted(str(out / f"{p}-s{s}") for p in ("a", "b", "broken", "c") for s in (0, 1))
    assert runs == want, logs  # every run once, by one of the copies; always with the seed suffix
    assert all("train.epochs=7 data.train_size=9" in c and f"data.cache={out}/cache" in c for c in calls)
    assert all(f"train.seed={c.split('--out ')[1].split()[0][-1]}" in c for c in calls)
    left = sorted(p.name for p in out.iterdir() if p.name.endswith(".claim"))
    assert left == ["broken-s0.claim", "broken-s1.claim"]  # kept, marked failed
    assert all((out / n / "failed").is_file() and "pid" in (out / n / "owner").read_text() for n in left)
    assert (out / "a-s0" / "wall.txt").read_text().split()[0].isdigit()
    # a third copy finds everything done or claimed, and says so
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "skip broken-s0: claimed" in res.stdout and "FAILED" in res.stdout
    assert len((out / "calls.txt").read_text().splitlines()) == len(calls)


def test_ablation_wall_time_counts_the_legs_of_a_resumed_run_only(tmp_path):
    """A run with last.pt is resumed and its earlier legs (wall.partial) are added to wall.txt; a
    run stopped in its first epoch (run files, no last.pt) starts over and its legs are dropped."""
    stub = tmp_path / "pointenet"
    stub.write_text(STUB)
    stub.chmod(0o755)
    out = tmp_path / "out"
    for run, files in (("a-s0", ("last.pt",)), ("b-s0", ("log.csv",))):
        (out / run).mkdir(parents=True)
        for f in files:
            (out / run / f).write_text("x")
        (out / run / "wall.partial").write_text("500\n")
    res = subprocess.run(["bash", str(SCRIPTS / "table7_ablation.sh"), str(out), "", "0", "a b"],
                         env=dict(os.environ, POINTENET=str(stub)), capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    calls = (out / "calls.txt").read_text().splitlines()
    assert "--resume" in calls[0] and "--overwrite" in calls[1]
    a, b = ((out / r / "wall.txt").read_text().split() for r in ("a-s0", "b-s0"))
    assert 500 <= int(a[0]) < 560 and a[1] == "resumed"
    assert int(b[0]) < 60 and len(b) == 1
    assert not (out / "a-s0" / "wall.partial").exists() and not (out / "b-s0" / "wall.partial").exists()


# ----------------------------------------------------------------------- det_frame_cost.py


def test_frame_cost_table_of_two_presets(tmp_path, capsys):
    cost = _script("det_frame_cost")
    presets = cost.det_sim_presets()
    assert presets[:2] == ["det-sim", "det-sim-mge"] and "det-sim-ssd-mge-dse-nod-noalpha" in presets
    assert len(presets) == len(list((ROOT / "src/pointenet/configs").glob("det-sim*.yaml")))
    assert cost.main(["--steps", "1", "--points", "1024", "--frames", "2", "--presets", "det-sim-ssd", "det-sim",
                      "--cache", str(tmp_path / "cache"), "--json", str(tmp_path / "cost.json")]) == 0
    text = capsys.readouterr().out
    rows = [ln for ln in text.splitlines() if ln.startswith("| `")]
    assert [r.split(" | ")[0] for r in rows] == ["| `det-sim-ssd`", "| `det-sim`"]
    assert "train × `det-sim`" in text and "| 2 × 1024 |" in rows[0]
    ref = rows[1].split(" | ")
    assert ref[5:9] == ["1.00", "1.00", "1.00", "1.00 |"]  # det-sim against itself
    res = json.loads((tmp_path / "cost.json").read_text())
    by = {r["preset"]: r for r in res["rows"]}
    assert res["steps"] == 1 and res["threads"] == 1 and res["reference"] == "det-sim"
    for r in by.values():
        assert r["train_s_per_frame"] > 0 and r["eval_s_per_frame"] > 0 and len(r["train_step_s"]) == 1
        assert r["train_s_per_frame"] == pytest.approx(r["train_step_s"][0] / 2)
    ssd = by["det-sim-ssd"]
    assert ssd["alone"] == "det-sim-ssd" and ssd["train_ratio_alone"] == 1.0
    assert ssd["train_ratio"] == pytest.approx(ssd["train_s_per_frame"] / by["det-sim"]["train_s_per_frame"])
    assert ssd["params"] == 497_105 and by["det-sim"]["params"] == 480_087  # the presets' own models


# ------------------------------------------------------- the single-stage control presets


def test_single_stage_control_presets_mirror_the_pointrcnn_ones():
    """det-sim-ssd-mge-dse-nod-noalpha / -learned differ from their single-stage rows exactly as
    det-sim-mge-dse-nod-noalpha / -learned differ from theirs: in ``model.plugin_args`` alone."""
    import torch

    from pointenet.models import create_model, load_preset

    def without(name, *keys):
        return {k: v for k, v in load_preset(name).items() if k != "model"}, \
            {k: v for k, v in load_preset(name)["model"].items() if k not in keys}

    rows = (("det-sim-ssd-mge-dse-nod-noalpha", "det-sim-ssd-mge-dse-nod", "det-sim-mge-dse-nod-noalpha"),
            ("det-sim-ssd-mge-dse-learned", "det-sim-ssd-mge-dse", "det-sim-mge-dse-learned"))
    for ssd, base, rcnn in rows:
        assert load_preset(ssd)["model"]["plugin_args"] == load_preset(rcnn)["model"]["plugin_args"]
        assert without(ssd, "plugin_args") == without(base)
        torch.manual_seed(0)
        count = [sum(p.numel() for p in create_model(preset=n).parameters() if p.requires_grad) for n in (ssd, base)]
        assert count[0] == count[1]
    assert create_model(preset="det-sim-ssd-mge-dse-nod-noalpha").plugin.loss_kwargs["alpha"] is None


# ------------------------------------------------------------------- the pilot table


def test_pilot_report_differences_to_the_base_row_by_hand(tmp_path):
    pilot = _script("det_pilot_report")
    _write_run(tmp_path / "base", "det-sim", 0, 30.0)
    _write_run(tmp_path / "clip10", "det-sim", 0, 34.0, seconds=(40.0, 20.0, 14.0))
    _write_run(tmp_path / "residual", "det-sim", 0, 0.0, finished=False)
    done, notes = pilot.collect(tmp_path)
    assert sorted(done) == ["base", "clip10"] and done["clip10"][0]["seed"] == 0
    assert any(n.startswith("residual:") and "not finished" in n for n in notes)
    lines = pilot.report(tmp_path).splitlines()
    rows = {ln.split(" | ")[0].lstrip("| "): ln.split(" | ") for ln in lines[2:] if ln.startswith("| ")}
    assert list(rows) == ["base", "clip10"]        # the script's order, not the folder's
    clip = rows["clip10"]
    # Car mod. 34 (base 30): +4.00; mean mod. (34 + 17 + 8.5) / 3 - (30 + 15 + 7.5) / 3 = 7/3
    assert clip[3] == "34.00" and clip[8] == "+4.00" and clip[9] == "+2.33"
    assert rows["base"][8] == "–"
    # seconds per frame: median epoch 20 s over 21 // 2 * 2 = 20 frames
    assert clip[11].rstrip(" |") == "1.000"
    assert "not finished" in lines[-1]


DETECTED = ["Car", "Pedestrian", "Cyclist"]


@pytest.fixture
def oracle_frames(tmp_path):
    """Two simulated test frames and, per frame, its boxes ``[M, 7]`` and labels ``[M]`` of the
    detected classes (label -1 types left out): what an oracle detector returns."""
    from pointenet.data.scenes import SimulatedScenes
    from pointenet.tasks.detection import gt_labels

    ds = SimulatedScenes("test", 2, 4096, cache=str(tmp_path))
    truth = []
    for i in range(2):
        f = ds[i]
        lab = gt_labels(f["gt_names"], DETECTED)
        truth.append((torch.as_tensor(f["gt_boxes"]).float()[lab >= 0], lab[lab >= 0]))
    return ds, truth


def test_det_recall_of_an_oracle_detector_is_one(oracle_frames):
    """A 'detector' that returns each frame's ground truth finds every object: detection recall 1;
    with proposals that are the boxes shifted by 2 m (IoU < 0.5 for every class), proposal
    recall 0."""
    rec = _script("det_recall")
    ds, truth = oracle_frames

    class Oracle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.classes, self.i = DETECTED, 0

        def forward(self, pts):
            boxes, lab = truth[self.i]
            self.i += 1
            return [{"boxes": boxes, "labels": lab, "scores": torch.ones(len(lab))}]

        def _stage1(self, pts):
            return None, None, torch.zeros(1, 1, 3), torch.zeros(1, 1, 8)

        def proposals(self, xyz, cls, reg):
            boxes, lab = truth[self.i - 1]
            return boxes + torch.tensor([2.0, 0, 0, 0, 0, 0, 0]), torch.ones(len(lab)), lab

    res = rec.recall(Oracle(), ds, frames=2)
    assert res["frames"] == 2
    found = {c: s for c, s in res["classes"].items() if s["objects"]}
    assert "Car" in found
    for s in found.values():
        assert s["detection_recall"] == 1.0 and s["proposal_recall"] == 0.0 and s["median_points"] >= 5


def test_det_inference_sweep_sets_and_restores_options_of_an_oracle_detector(oracle_frames):
    """A 'detector' that returns each frame's ground truth, capped at its ``rcnn.max_detections``:
    its own options score what ``evaluate`` gives it directly (above 0; below 100 on two frames,
    where the devkit's 40 recall points outnumber the objects), the row ``rcnn.max_detections=0``
    scores 0, and the model's options are restored after the sweep; malformed rows are refused."""
    from torch.utils.data import DataLoader

    from pointenet.tasks import detection as T

    sw = _script("det_inference_sweep")
    assert sw.parse_row("rpn.nms_test=0.7, rcnn.max_detections=100") == {
        "rpn": {"nms_test": 0.7}, "rcnn": {"max_detections": 100}}
    for bad in ("nms_test=0.7", "rpn.nms_test", "stage.nms=1"):
        with pytest.raises(SystemExit):
            sw.parse_row(bad)
    ds, truth = oracle_frames

    class Oracle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.classes, self.rpn_cfg, self.rcnn_cfg = DETECTED, {"gt_margin": 0.2}, {"max_detections": 100}

        def forward(self, pts):
            k = self.rcnn_cfg["max_detections"]
            return [{"boxes": boxes[:k], "labels": lab[:k], "scores": torch.ones(len(lab))[:k],
                     "seg_scores": torch.zeros(pts.shape[1])} for boxes, lab in truth[:len(pts)]]

    model = Oracle()
    res = sw.sweep(model, ds, [{}, {"rcnn": {"max_detections": 0}}])
    direct = T.evaluate(model, DataLoader(ds, batch_size=2, collate_fn=T.collate), ds)
    assert res[0]["car_3d_moderate"] == pytest.approx(direct["car_3d_moderate"]) and direct["car_3d_moderate"] > 0
    assert res[1]["car_3d_moderate"] == 0.0 and res[1]["mean_3d_moderate"] == 0.0
    assert res[1]["set"] == {"rcnn": {"max_detections": 0}} and model.rcnn_cfg == {"max_detections": 100}
    with pytest.raises(SystemExit, match="unknown rcnn"):
        sw.apply_row(model, {"rcnn": {"nms": 0.1}})
    with pytest.raises(SystemExit, match="no 'head'"):
        sw.apply_row(model, {"head": {"pre_nms": 10}})


@pytest.mark.parametrize("shift", [0.0, 2.0])
def test_det_recall_reads_the_single_stage_candidates(oracle_frames, shift):
    """A single-stage stub whose candidates sit on the true centres with the residual codes of the
    true boxes moved by ``shift`` metres and their classes' logits: candidate ('proposal') recall 1
    (0 when moved 2 m: every IoU below 0.5); its detections are the truth: recall 1."""
    from pointenet.models.detector.coders import ResidualCoder

    rec = _script("det_recall")
    ds, truth = oracle_frames
    sizes = torch.tensor([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]])

    class OracleSSD(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.classes, self.i, self.coder, self.mean_sizes = DETECTED, 0, ResidualCoder(True), sizes

        def forward(self, pts):
            boxes, lab = truth[self.i]
            self.i += 1
            return [{"boxes": boxes, "labels": lab, "scores": torch.ones(len(lab))}]

        def head(self, pts):
            boxes, lab = truth[self.i - 1]
            moved = boxes + torch.tensor([shift, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            reg = self.coder.encode(moved, self.coder.anchors_from_points(boxes[:, :3], sizes[lab]))
            cls = torch.full((len(lab), 3), -9.0).scatter(1, lab[:, None], 9.0)
            return {"xyz": boxes[None, :, :3], "cls": cls[None], "reg": reg[None]}

    res = rec.recall(OracleSSD(), ds, frames=2)
    found = {c: s for c, s in res["classes"].items() if s["objects"]}
    assert "Car" in found
    for s in found.values():
        assert s["detection_recall"] == 1.0 and s["proposal_recall"] == (1.0 if shift == 0 else 0.0)
        assert s["proposals_per_frame"] > 0


@pytest.mark.parametrize("shift", [0.0, 2.0])
def test_det_recall_proposal_ap_scores_the_stage1_proposals(oracle_frames, shift):
    """A two-stage stub whose stage-1 proposals are each frame's true boxes moved by ``shift``
    metres, each twice (the copy one score lower, for the NMS to drop), and whose detections are
    empty: ``proposal_ap`` gives what ``evaluate`` gives a detector returning the truth (above 0),
    and 0 when the proposals are moved 2 m (every IoU below 0.5)."""
    from torch.utils.data import DataLoader

    from pointenet.tasks import detection as T

    rec = _script("det_recall")
    ds, truth = oracle_frames

    class TwoStage(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.classes, self.rpn_cfg = DETECTED, {"gt_margin": 0.2}
            self.rcnn_cfg, self.frames = {"nms_thresh": 0.1, "max_detections": 100}, iter(truth)

        def _stage1(self, pts):
            return None, None, torch.zeros(len(pts), pts.shape[1], 3), torch.zeros(len(pts), pts.shape[1], 8)

        def proposals(self, xyz, cls, reg):                  # called once per frame, in order
            boxes, lab = next(self.frames)
            moved = boxes + torch.tensor([shift, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            score = torch.linspace(0.9, 0.5, len(lab))
            return torch.cat([moved, moved]), torch.cat([score, score - 0.1]), torch.cat([lab, lab])

        def dse_scores(self, plug):
            return None

    class Truth(torch.nn.Module):
        classes, rpn_cfg = DETECTED, {"gt_margin": 0.2}

        def forward(self, pts):
            return [{"boxes": b, "labels": lab, "scores": torch.linspace(0.9, 0.5, len(lab)),
                     "seg_scores": torch.zeros(pts.shape[1])} for b, lab in truth[:len(pts)]]

    res = rec.proposal_ap(TwoStage(), ds, frames=2)
    direct = T.evaluate(Truth(), DataLoader(ds, batch_size=2, collate_fn=T.collate), ds)
    if shift == 0:
        assert direct["car_3d_moderate"] > 0
        for key in ("car_3d_moderate", "car_bev_moderate", "mean_3d_moderate"):
            assert res[key] == pytest.approx(direct[key])
    else:
        assert res["car_3d_moderate"] == 0.0 and res["mean_3d_moderate"] == 0.0



@pytest.mark.parametrize("command", [["train"], ["detect", "train"]])
def test_run_from_checkpoint_rebuilds_the_run_files_the_trainer_wrote(capsys, tmp_path, command):
    """A run folder rebuilt from a checkpoint (as from a shipped model, the ``best.pt`` of its run)
    holds the trainer's own ``config.yaml``, ``log.csv`` and ``metrics.json``: the test split is
    evaluated anew and must give the same figures (the classifier's test OA is not 0 or 1 here, so
    that a different evaluation would show)."""
    from conftest import TINY, run

    tiny_det = ["data.num_points=1024", "data.train_size=2", "data.val_size=1", "data.test_size=2",
                "data.cache=null", "train.epochs=1", "train.batch_size=2"]
    extra = TINY + ["train.epochs=1"] if command == ["train"] else tiny_det  # best.pt: the last epoch
    code, _, err = run(capsys, *command, "--out", str(tmp_path / "run"), "--no-progress", *extra)
    assert code == 0, err
    rebuild = _script("run_from_checkpoint")
    got = rebuild.rebuild(tmp_path / "run" / "best.pt", tmp_path / "again", wall=42)
    want = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert got == want and any(k.startswith("test_") for k in want)
    if command == ["train"]:
        assert 0.0 < want["test_oa"] < 1.0, want
    for name in ("config.yaml", "log.csv", "metrics.json"):
        assert (tmp_path / "again" / name).read_text() == (tmp_path / "run" / name).read_text(), name
    assert (tmp_path / "again" / "wall.txt").read_text() == "42\n"
    with pytest.raises(SystemExit, match="already holds a run"):
        rebuild.rebuild(tmp_path / "run" / "best.pt", tmp_path / "again")
    early = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    early["config"]["train"]["epochs"] = 2                                  # the run went on
    torch.save(early, tmp_path / "early.pt")
    with pytest.raises(SystemExit, match="last epoch"):
        rebuild.rebuild(tmp_path / "early.pt", tmp_path / "third")


# ------------------------------------------------- the docs' Table 7 against the kept runs

def _docs_table7_rows() -> list[list[str]]:
    text = (ROOT / "docs" / "detection-results.md").read_text(encoding="utf-8")
    section = text.split("### Table 7 at the five-epoch budget", 1)[1].split("\n### ", 1)[0]
    return [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in section.splitlines() if line.startswith("| ")]


def _kept_runs(report) -> dict[tuple[str, int], dict]:
    """``{(preset, seed): metrics.json}`` of the finished runs in results/table7, read by the
    report's own ``collect``."""
    done, _ = report.collect(ROOT / "results" / "table7")
    return {(preset, seed): run["metrics"] for preset, runs in done.items() for seed, run in runs.items()}


def test_docs_table7_per_seed_rows_are_the_kept_runs_figures(report):
    """docs/detection-results.md's per-seed Table 7 holds one row per run kept in results/table7,
    each with its metrics.json figures (APs to 2 decimals, distance bands to 1) and its source
    (transcribed where metrics.json says so): a run committed without its docs row, or a figure
    edited by hand, fails here."""
    rows = {(r[1].strip("`"), int(r[2])): r for r in _docs_table7_rows() if len(r) == 11 and r[2].isdigit()}
    runs = _kept_runs(report)
    assert rows.keys() == runs.keys()
    for key, r in rows.items():
        m = runs[key]
        assert r[3:9] == [f"{m['test_' + k]:.2f}" for k, _ in report.AP_COLUMNS], key
        assert r[9] == " / ".join(f"{m['test_' + k]:.1f}" for k, _ in report.BANDS), key
        assert r[10] == ("transcribed" if "recorded" in m else "run"), key


def test_docs_table7_means_are_the_kept_runs_means(report):
    """The docs' mean ± sample std rows (``| name (`preset`) | ...``), recomputed from the kept runs
    with the statistics module, for every preset whose three seeds are kept."""
    runs = _kept_runs(report)
    done = {p for p, _ in runs if all((p, s) in runs for s in (0, 1, 2))}
    rows = {r[0].rsplit("(`", 1)[1].rstrip("`)"): r for r in _docs_table7_rows()
            if len(r) == 7 and r[0].endswith("`)")}
    assert done <= rows.keys()
    for preset in done:
        want = []
        for k, _ in report.AP_COLUMNS:
            v = [runs[preset, s]["test_" + k] for s in (0, 1, 2)]
            want.append(f"{statistics.mean(v):.2f} ± {statistics.stdev(v):.2f}")
        assert rows[preset][1:] == want, preset
