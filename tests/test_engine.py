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
    ref(*x)
print(applied, allocator_setting(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
@pytest.mark.parametrize("tuned", [True, False])
def test_tuned_allocator_reuses_freed_tensors(tuned):
    """Oracle: page faults. Once the heap has grown, repeating the reference's forward (large
    [B, C, G, K] temporaries) needs no new pages with the tuning; glibc's default maps and faults
    in each large block again (~120,000 faults for one forward at batch 4 here). The trim threshold
    once wrapped to 0 in ``mallopt``'s C int, which gave every freed block back."""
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


# ------------------------------------------------------------------- typed config sections


@pytest.mark.parametrize("preset,override,named", [
    ("synthetic", "train.epoch=3", "train.epochs"),
    ("synthetic", "data.num_point=64", "data.num_points"),
    ("synthetic", "model.embed_dimm=16", "model.embed_dim"),
    ("synthetic", "model.surface_neighbors=[4,2,null,null]", "model.surface_neighbours"),  # a stage key
    ("synthetic", "trian.epochs=3", "train"),
    ("synthetic", "epoch=3", "train.epochs"),
    ("synthetic-parts", "model.decoder_dim=[8,8,8]", "model.decoder_dims"),
    ("synthetic-parts", "train.miou_protocl=release", "train.miou_protocol"),
    ("pointnn-synthetic", "model.gama=5", "model.gamma"),
    ("det-sim", "train.rotate_rang=0.5", "train.rotate_range"),
    ("det-sim", "data.frame_sed=1", "data.frame_seed"),
    ("det-sim", "model.plugin_sise=kitti", "model.plugin_size"),
])
def test_unknown_override_keys_name_the_closest_valid_key(preset, override, named):
    """Oracle: the key the typo was meant to be (difflib's closest), in every section and task."""
    with pytest.raises(ValueError, match="no section|unknown") as err:
        load_config(preset, overrides=[override])
    assert named in str(err.value) and override.split("=")[0] in str(err.value)


def test_unknown_keys_in_a_yaml_file_name_the_file_and_key(tmp_path):
    import yaml

    from pointenet.models import load_preset

    for section, key, named in (("train", "epoch", "train.epochs"), ("data", "num_point", "data.num_points"),
                                ("model", "embed_dims", "model.embed_dim")):
        cfg = load_preset("synthetic")
        cfg[section][key] = cfg[section].pop(named.split(".")[1], 3)
        path = tmp_path / f"{section}.yaml"
        path.write_text(yaml.safe_dump(cfg))
        with pytest.raises(ValueError, match="unknown key") as err:
            load_config(file=str(path))
        assert str(path) in str(err.value) and f"{section}.{key}" in str(err.value) and named in str(err.value)


def test_every_preset_passes_the_strict_check_and_parses():
    """Each shipped preset, as written, uses only declared keys, and its sections build."""
    from pointenet.engine.sections import DataSection, TrainSection, model_keys
    from pointenet.models import list_presets, load_preset

    assert len(list_presets()) >= 14
    for name in list_presets():
        raw = load_preset(name)
        assert load_config(name) == raw
        assert set(raw["model"]) <= set(model_keys(raw["model"])), name
        assert DataSection.from_dict(raw["data"]).options() == raw["data"], name
        train = TrainSection.from_dict(raw["train"])
        assert all(getattr(train, k) == v for k, v in raw["train"].items()), name


def test_data_section_declares_every_loader_option():
    """The union of the loaders' options (what ``data/spec.py`` passes on) is the data section."""
    import inspect
    import re

    from pointenet.data import spec
    from pointenet.engine.sections import DataSection

    source = inspect.getsource(spec)
    passed = {k for args in re.findall(r"_pick\(options, ([^)]*)\)", source) for k in re.findall(r'"(\w+)"', args)}
    passed |= {f"{s}_size" for s in ("train", "val", "test")}
    assert len(passed) >= 12 and passed <= set(DataSection.keys()), passed - set(DataSection.keys())


def test_train_section_defaults_are_the_tasks_defaults():
    """The section's filled-in defaults change nothing: each task's augmentation with the
    section's options equals the one with a bare dict, for the same seed."""
    from pointenet.data.transforms import augment
    from pointenet.engine.sections import TrainSection
    from pointenet.tasks.detection import augment_scene

    x = torch.rand(3, 64, 6, generator=torch.Generator().manual_seed(0))
    names = ["scale_translate", "rotate_z", "jitter", "shuffle"]
    bare = augment(x, {"augment": names}, torch.Generator().manual_seed(1))[0]
    typed = augment(x, TrainSection(augment=names).options(), torch.Generator().manual_seed(1))[0]
    assert torch.equal(bare, typed)
    boxes = [torch.rand(2, 7, generator=torch.Generator().manual_seed(2))] * 3
    scene = ["flip", "rotate", "scale"]
    a = augment_scene(x[..., :4], boxes, {"augment": scene}, torch.Generator().manual_seed(3))
    b = augment_scene(x[..., :4], boxes, TrainSection(augment=scene).options(), torch.Generator().manual_seed(3))
    assert torch.equal(a[0], b[0]) and all(torch.equal(p, q) for p, q in zip(a[1], b[1]))
    options = TrainSection().options()
    assert "label_smoothing" not in options and "scale_range" not in options  # task-specific defaults


def test_make_optimizer_reads_the_section_with_its_defaults():
    from pointenet.engine.trainer import make_optimizer, make_scheduler

    params = [torch.nn.Parameter(torch.zeros(2))]
    opt = make_optimizer(params, {"lr": "3e-3"})  # YAML reads 3e-3 as a string
    assert isinstance(opt, torch.optim.SGD)
    group = opt.param_groups[0]
    assert (group["lr"], group["momentum"], group["weight_decay"]) == (0.003, 0.9, 0.0)
    sched = make_scheduler(opt, {"lr": 0.003, "epochs": 4, "scheduler": "step", "step_size": 2})
    assert (sched.step_size, sched.gamma) == (2, 0.5)
    with pytest.raises(ValueError, match="train.lr"):
        make_optimizer(params, {})
    with pytest.raises(ValueError, match="train.momentun.*train.momentum"):
        make_optimizer(params, {"lr": 0.1, "momentun": 0.5})


def test_trainer_rejects_unknown_keys_of_a_python_config(tmp_path):
    cfg = load_config(overrides=TINY)
    cfg["train"]["epoch"] = 3
    with pytest.raises(ValueError, match="train.epochs"):
        Trainer(cfg, tmp_path, progress=False)


# --------------------------------------------------------------------- layering (engine / tasks)


def test_no_task_module_imports_the_engine_or_the_command():
    """``tasks/`` is glue below the engine: no import of ``engine`` or ``cli`` at any depth."""
    import ast

    import pointenet.tasks

    root = Path(pointenet.tasks.__file__).parent
    for path in sorted(root.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            assert not any(n.split(".")[0] in ("engine", "cli") or n.startswith(("pointenet.engine", "pointenet.cli"))
                           for n in names), (path.name, names)


def test_the_registry_carries_each_models_task(monkeypatch):
    from torch import nn

    from pointenet.models import registry
    from pointenet.tasks import TASK_OF_MODEL, classification, task_for

    assert TASK_OF_MODEL == {"pointenet-cls": "classification", "point-nn": "classification",
                             "pointenet-partseg": "partseg", "pointrcnn": "detection", "point-ssd": "detection"}
    monkeypatch.setattr(registry, "_MODELS", dict(registry._MODELS))
    monkeypatch.setattr(registry, "_TASKS", dict(registry._TASKS))

    @registry.register_model("my-classifier", task="classification")
    class Mine(nn.Module):
        def __init__(self, num_classes: int = 2, width: int = 8):
            super().__init__()

    assert task_for("my-classifier") == ("classification", classification)
    assert set(registry.model_options("my-classifier")) == {"num_classes", "width"}
    with pytest.raises(ValueError, match="cannot be trained"):
        task_for("pointenet-plugin")


def test_old_import_paths_still_work():
    from pointenet.data.build import build_split as moved_split
    from pointenet.engine.predict import predict_folder
    from pointenet.engine.runtime import select_device as moved_device
    from pointenet.engine.trainer import build_split, data_options, select_device
    from pointenet.cli.detect_predict import predict_folder as cli_predict

    assert build_split is moved_split and select_device is moved_device and cli_predict is predict_folder
    assert data_options({"spec": "x", "num_points": 3, "cache": None}) == {"cache": None}
    assert select_device("cpu") == torch.device("cpu")


def test_configuration_page_lists_every_declared_key():
    from pointenet.engine.sections import DataSection, TrainSection

    page = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    for section in (DataSection, TrainSection):
        table = page[page.index(f"## `{section.NAME}:` keys"):]
        table = table[:table.index("\n## ")]
        missing = [k for k in section.keys() if f"`{k}`" not in table]
        assert not missing, (section.NAME, missing)


def _folder_tree(root: Path, per_class: int = 10) -> Path:
    """Two classes of 64-point clouds (``<class>/train/*.xyz``): round and flat blobs."""
    import numpy as np

    rng = np.random.default_rng(0)
    for name, squash in (("round", 1.0), ("flat", 0.15)):
        (root / name / "train").mkdir(parents=True)
        for i in range(per_class):
            np.savetxt(root / name / "train" / f"{i}.xyz", rng.normal(size=(64, 3)) * [1, 1, squash])
    return root


def test_val_fraction_zero_trains_on_every_shape_and_keeps_the_last_epoch(tmp_path):
    """``data.val_fraction=0``: every train file is trained on, no validation runs, and ``best.pt``
    is the last epoch's weights (a final model trained for a fixed epoch count)."""
    from pointenet.cli.main import main
    from pointenet.data.build import build_split

    data, out = _folder_tree(tmp_path / "data"), tmp_path / "run"
    args = ["--preset", "modelnet10", "--data", f"folder:{data}", "--out", str(out), "--no-progress",
            *[a for a in TINY if a.startswith("model.")], "data.num_points=64", "model.num_points=64",
            "data.val_fraction=0", "train.epochs=3", "train.batch_size=4"]
    assert main(["train", *args]) == 0
    cfg = load_checkpoint(out / "last.pt")["config"]
    assert len(build_split(cfg, "train")) == 20 and len(build_split(cfg, "val")) == 0
    with (out / "log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["epoch"] for r in rows] == ["1", "2", "3"] and all(r["val_oa"] == "" for r in rows)
    best, last = load_checkpoint(out / "best.pt"), load_checkpoint(out / "last.pt")
    assert best["epoch"] == last["epoch"] == 3
    assert all(torch.equal(best["model"][k], last["model"][k]) for k in last["model"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["best_epoch"] == 3 and metrics["val_oa"] is None
    # the default carves 10 % of each class out of train
    cfg["data"].pop("val_fraction")
    assert len(build_split(cfg, "train")) == 18 and len(build_split(cfg, "val")) == 2
