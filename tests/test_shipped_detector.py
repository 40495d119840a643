"""The shipped ``det-sim`` detector: it is the model card's model, and ``detect predict --model
det-sim`` plus ``detect eval`` run out of the box on simulated KITTI trees (frames from a seed no
training split uses) and on the real frames of ``../shared/data/kitti``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import SHARED_DATA, run
from pointenet.engine.checkpoint import open_model, shipped_models

CARD = Path(__file__).resolve().parents[1] / "docs" / "model-cards" / "det-sim.md"
#: Car 3D AP_R40 moderate of the shipped model on the 8 frames of ``write_simulated_kitti(ROOT, 8,
#: seed=11)`` (70 cars) must stay above this (measured: 74.6; with 8 frames R40 moves in steps of
#: 2.5). A broken checkpoint, box conversion, calibration or point sampling gives ~0.
SHIPPED_MIN_CAR_MOD = 30.0

pytestmark = pytest.mark.skipif("det-sim" not in shipped_models(), reason="no shipped det-sim weights in this checkout")


def test_shipped_det_sim_is_the_card_s_model():
    model, ckpt, _ = open_model(None, "det-sim")
    cfg = ckpt["config"]
    assert ckpt["task"] == "detection" and list(ckpt["classes"]) == ["Car", "Pedestrian", "Cyclist"]
    assert ckpt["model_config"]["name"] == "pointrcnn"
    assert ckpt["model_config"]["rpn"]["proposal_nms"] == "per_class"
    assert cfg["data"]["train_size"] == 1000 and cfg["data"]["sampling"] == "range_weighted"
    assert cfg["train"]["schedule_per"] == "step" and cfg["train"]["grad_clip"] == 10
    card = CARD.read_text()
    assert f"{cfg['train']['epochs']} epochs" in card and f"{sum(p.numel() for p in model.parameters()):,}" in card


def _predict_and_eval(capsys, root: Path, out: Path, split: str = "training") -> dict:
    code, text, err = run(capsys, "detect", "predict", "--model", "det-sim", "--data", f"kitti:{root}", "--split",
                          split, "--out", str(out), "--json", "--no-progress")
    assert code == 0, err
    frames = json.loads(text)["frames"]
    assert len(list(out.glob("*.txt"))) == frames > 0
    code, text, err = run(capsys, "detect", "eval", "--data", f"kitti:{root}", "--predictions", str(out), "--json")
    assert code == 0, err
    return json.loads(text)


def test_shipped_det_sim_detects_simulated_kitti_frames(capsys, tmp_path):
    from pointenet.data.lidar_sim import write_simulated_kitti

    root = tmp_path / "kitti"
    write_simulated_kitti(root, 8, seed=11)
    res = _predict_and_eval(capsys, root, tmp_path / "pred")
    assert res["car"]["3d_r40"]["moderate"] >= SHIPPED_MIN_CAR_MOD, res["car"]


def test_shipped_det_sim_reads_and_scores_the_real_kitti_frames(capsys, tmp_path):
    root = SHARED_DATA / "kitti"
    if not (root / "training" / "label_2").is_dir():
        pytest.skip("../shared/data/kitti is absent")
    res = _predict_and_eval(capsys, root, tmp_path / "pred")
    assert set(res) >= {"car", "pedestrian", "cyclist"}
    assert 0.0 <= res["car"]["3d_r40"]["moderate"] <= 100.0
