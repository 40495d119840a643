"""Every tutorial in examples/ runs, in its --tiny setting, and prints what it promises.

Each script is run as a user would run it (a subprocess, one thread) and ends with a
``result: {json}`` line, which these tests check."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def run_example(name: str, *args: str, timeout: int = 300) -> tuple[dict, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True,
                         timeout=timeout, env=env, cwd=ROOT)
    assert res.returncode == 0, f"{name} failed:\n{res.stdout}\n{res.stderr}"
    lines = [line for line in res.stdout.splitlines() if line.startswith("result: ")]
    assert len(lines) == 1, res.stdout
    return json.loads(lines[0][len("result: "):]), res.stdout


def test_every_example_is_tested_and_documented():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert scripts == ["export_onnx.py", "feature_retrieval.py", "mge_in_a_detector.py", "own_dataset.py"]
    for name in scripts:
        text = (EXAMPLES / name).read_text()
        assert text.startswith('"""') and "--tiny" in text, name  # a docstring that says how to run it


def test_own_dataset_trains_evaluates_and_predicts(tmp_path):
    result, out = run_example("own_dataset.py", "--tiny", "--out", str(tmp_path))
    assert (tmp_path / "run" / "best.pt").is_file() and (tmp_path / "run" / "log.csv").is_file()
    assert result["classes"] == ["cube", "cylinder", "sphere", "torus"]
    assert result["eval_split"] == "test"
    assert result["oa"] > 0.4  # four classes: chance is 0.25
    assert len(result["predictions"]) == 20
    assert {p["label"] for p in result["predictions"]} <= set(result["classes"])
    assert "pointenet train --preset synthetic --data folder:" in out


def test_feature_retrieval_finds_each_query_first():
    result, out = run_example("feature_retrieval.py", "--tiny")
    assert result["model"] == "modelnet10" and result["queries"] >= 6
    assert result["self_retrieved_first"] == 1.0  # the query, encoded alone, matches its gallery copy
    assert result["precision_at_5"] > result["chance_precision"]


def test_mge_plugin_adds_per_point_features_to_a_detector():
    result, out = run_example("mge_in_a_detector.py", "--tiny")
    n = result["points"]
    assert result["plugin_features"] == [2, n, result["plugin_out_dim"]]  # one row per input point
    alone, plugged = result["detector alone"], result["detector + MGE"]
    assert plugged["params"] > alone["params"]
    assert plugged["train_loss_last"] < plugged["train_loss_first"]
    assert plugged["foreground_iou"] > 0.5


@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnx") is None,
                    reason="onnx / onnxruntime not installed")
def test_export_onnx_matches_torch(tmp_path):
    result, out = run_example("export_onnx.py", "--tiny", "--out", str(tmp_path / "m.onnx"))
    assert (tmp_path / "m.onnx").is_file()
    assert result["max_abs_diff"] < 1e-4 and result["same_argmax"]
    assert result["output_shape"][0] == 3  # a batch size other than the traced one (dynamic batch)
