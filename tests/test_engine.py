"""Engine: configs and overrides, checkpoints, resume, determinism, and a short real training."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pointenet.engine import runtime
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



_FAULTS = """
import resource, torch
from pointenet.benchmarks.reference import reference_from
from pointenet.benchmarks.runner import _calibrated, sample_inputs
from pointenet.engine.runtime import allocator_setting, tune_allocator
applied = tune_allocator()
torch.set_num_threads(1)
fast = _calibrated("modelnet40", torch.device("cpu"))
ref = reference_from(fast).eval()
x = sample_inputs(fast, 4, torch.Generator().manual_seed(0))
with torch.no_grad():
    ref(*x)  # warm-up: the heap grows to its working size once
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(3):
        ref(*x)
print(applied, allocator_setting(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
@pytest.mark.parametrize("tuned", [True, False])
def test_tuned_allocator_reuses_freed_tensors(tuned):
    """Oracle: page faults. Once the heap has grown, repeating the reference's forward (large
    [B, C, G, K] temporaries) needs no new pages with the tuning; glibc's default maps and faults
    in each large block again (~440,000 faults here). The trim threshold once wrapped to 0 in
    ``mallopt``'s C int, which gave every freed block back (~620,000)."""
    env = dict(os.environ, POINTENET_NO_MALLOPT="" if tuned else "1")
    out = subprocess.run([sys.executable, "-c", _FAULTS], env=env, capture_output=True, text=True, check=True)
    applied, setting, faults = out.stdout.split()
    assert (applied, setting) == (("True", "tuned") if tuned else ("False", "default"))
    if tuned:
        assert int(faults) < 2000
    elif "[always]" not in Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text():
        assert int(faults) > 20000  # a fresh mmap per large block (fewer with huge pages always on)


def test_allocator_settings_fit_a_c_int(monkeypatch):
    """``mallopt(int, int)``: every value passed must fit, or ctypes wraps it silently."""
    calls = []

    class FakeLibc:
        class mallopt:  # noqa: N801 - stands in for the C function
            def __new__(cls, param, value):
                calls.append((param, value))
                return 1
    monkeypatch.delenv("POINTENET_NO_MALLOPT", raising=False)
    monkeypatch.setitem(runtime._setting, "allocator", "default")  # restored afterwards
    monkeypatch.setattr(runtime.sys, "platform", "linux")
    monkeypatch.setattr(runtime.ctypes, "CDLL", lambda name: FakeLibc)
    assert runtime.tune_allocator()
    assert calls == [(-4, 0), (-1, 2**31 - 1)]  # M_MMAP_MAX = 0, M_TRIM_THRESHOLD = INT_MAX
    assert runtime.allocator_setting() == "tuned"


def test_cpu_description_reads_the_model_name(monkeypatch):
    """The bench report's CPU: the first ``model name`` of a cpuinfo text, then PyTorch's
    vector capability; the platform's processor name where cpuinfo has none."""
    capability = torch.backends.cpu.get_cpu_capability()
    info = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B12\n\nprocessor\t: 1\nmodel name\t: other\n"
    assert runtime.cpu_description(info) == f"AMD EPYC 7B12 ({capability})"
    monkeypatch.setattr("platform.processor", lambda: "x86_64-test")
    assert runtime.cpu_description("processor\t: 0\n") == f"x86_64-test ({capability})"
