"""Engine: configs and overrides, checkpoints, resume, determinism, and a short real training."""

import csv
import json

import pytest
import torch

from pointenet.engine.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from pointenet.engine.config import apply_override, load_config
from pointenet.engine.trainer import Trainer
from pointenet.tasks.classification import smoothed_cross_entropy

from conftest import TINY


def test_overrides_parse_yaml_values():
    cfg = load_config(overrides=["train.epochs=3", "model.surface_neighbours=[4,2,null,null]", "lr=0.5"])
    assert cfg["train"]["epochs"] == 3 and cfg["train"]["lr"] == 0.5
    assert cfg["model"]["surface_neighbours"] == [4, 2, None, None]
    with pytest.raises(ValueError, match="key=value"):
        apply_override(cfg, "epochs")
    with pytest.raises(ValueError, match="no section"):
        apply_override(cfg, "nonsense=1")


def test_smoothed_cross_entropy_hand_case():
    logits = torch.tensor([[2.0, 0.0, 0.0]])
    logp = logits.log_softmax(-1)[0]
    expected = -(0.8 * logp[0] + 0.1 * logp[1] + 0.1 * logp[2])
    assert torch.allclose(smoothed_cross_entropy(logits, torch.tensor([0]), 0.2), expected)


def test_checkpoint_atomic_and_clear_errors(tmp_path):
    path = tmp_path / "c.pt"
    save_checkpoint(path, {"task": "x", "model": {}})
    assert load_checkpoint(path)["task"] == "x"
    assert not list(tmp_path.glob("*.tmp"))
    (tmp_path / "bad.pt").write_bytes(path.read_bytes()[:50])
    with pytest.raises(ValueError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a pointenet checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_from_another_model_fails_clearly(tiny_run, tmp_path):
    ckpt = load_checkpoint(tiny_run / "best.pt")
    ckpt["model_config"] = dict(ckpt["model_config"], embed_dim=18)
    with pytest.raises(ValueError, match="do not fit"):
        model_from_checkpoint(ckpt)


def _losses(out):
    with open(out / "log.csv") as fh:
        return [float(r["train_loss"]) for r in csv.DictReader(fh)]


def test_same_seed_same_loss_curve(tmp_path):
    cfg = lambda: load_config(overrides=TINY)  # noqa: E731
    Trainer(cfg(), tmp_path / "a", progress=False).fit()
    Trainer(cfg(), tmp_path / "b", progress=False).fit()
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")


def test_resume_continues_to_same_result(tmp_path):
    full = Trainer(load_config(overrides=TINY + ["train.epochs=3"]), tmp_path / "full", progress=False).fit()
    Trainer(load_config(overrides=TINY + ["train.epochs=3"]), tmp_path / "part", progress=False).fit(stop_after=2)
    resumed = Trainer(load_config(overrides=TINY + ["train.epochs=3"]), tmp_path / "part", progress=False)
    resumed.resume(tmp_path / "part" / "last.pt")
    assert resumed.epoch == 2
    metrics = resumed.fit()
    assert _losses(tmp_path / "part") == pytest.approx(_losses(tmp_path / "full"), rel=1e-5)
    assert metrics["test_oa"] == pytest.approx(full["test_oa"])


def test_outputs_written(tiny_run):
    for name in ("config.yaml", "last.pt", "best.pt", "log.csv", "metrics.json"):
        assert (tiny_run / name).is_file()
    metrics = json.loads((tiny_run / "metrics.json").read_text())
    assert {"test_oa", "test_macc", "val_oa", "params"} <= set(metrics)
    ckpt = load_checkpoint(tiny_run / "best.pt")
    assert {"model", "optimizer", "scheduler", "epoch", "rng", "config", "version"} <= set(ckpt)


def test_short_training_beats_chance(tmp_path):
    overrides = ["model.num_points=256", "data.num_points=256", "model.embed_dim=18", "model.k=12",
                 "model.surface_neighbours=[12,8,null,null]", "data.train_size=480", "data.val_size=120",
                 "data.test_size=240", "train.epochs=5", "train.batch_size=24", "train.optimizer=adamw",
                 "train.lr=0.003", "train.weight_decay=0.01", "train.min_lr=0.0001"]
    metrics = Trainer(load_config(overrides=overrides), tmp_path, progress=False).fit()
    assert metrics["test_oa"] > 0.35  # 12 classes: chance is 0.083


def test_slim_checkpoint_predicts_the_same_and_drops_paths(tiny_run, tmp_path):
    from pointenet.engine.checkpoint import slim_checkpoint

    ckpt = load_checkpoint(tiny_run / "best.pt")
    ckpt["config"]["data"]["spec"] = "folder:/some/private/path"
    save_checkpoint(tmp_path / "full.pt", {k: v for k, v in ckpt.items() if k not in ("format", "version", "git")})
    slim = load_checkpoint(slim_checkpoint(tmp_path / "full.pt", tmp_path / "slim.pt"))
    assert "optimizer" not in slim and "rng" not in slim and slim["config"]["data"]["spec"] == "folder"
    x = torch.rand(2, 128, 3)
    with torch.no_grad():
        assert torch.equal(model_from_checkpoint(slim)(x), model_from_checkpoint(ckpt)(x))
