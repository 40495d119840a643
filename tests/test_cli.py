"""The command line: info, train/eval/predict on tiny runs, real PCD files, and bad input."""

import json

import numpy as np
import pytest

from pointenet.cli.main import main
from pointenet.data.io import write_pcd
from conftest import run



@pytest.mark.parametrize("preset,params", [("modelnet40", 1162456), ("scanobjectnn", 4702931),
                                           ("shapenetpart", 8685232)])
def test_info_json_reports_release_parameter_counts(capsys, preset, params):
    code, out, _ = run(capsys, "info", preset, "--json")
    info = json.loads(out)
    assert code == 0 and info["params"] == params
    assert info["flops"] > 0 and info["params_active"] <= params


def test_info_flops_do_not_depend_on_the_in_place_eval_path(capsys):
    """The eval path accumulates products in place (``addmm_``); with gradients on, the same
    model runs out of place only: both counts must agree (they did not before ``addmm_`` was
    mapped: 1.08 instead of 2.04 GFLOP)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from pointenet.models import create_model

    _, out, _ = run(capsys, "info", "modelnet40", "--json")
    model = create_model(preset="modelnet40").eval()
    with FlopCounterMode(display=False) as counter:
        model(torch.rand(1, 1024, 3))
    assert json.loads(out)["flops"] == counter.get_total_flops() > 2e9


def test_eval_and_predict_round_trip(capsys, tiny_run, tmp_path):
    code, out, _ = run(capsys, "eval", "--checkpoint", str(tiny_run / "best.pt"), "--json")
    res = json.loads(out)
    metrics = json.loads((tiny_run / "metrics.json").read_text())
    assert code == 0 and res["oa"] == pytest.approx(metrics["test_oa"])
    from pointenet.data.synthetic import make_sample

    pts, label = make_sample(3, "test", 128)
    np.save(tmp_path / "a.npy", pts)
    write_pcd(tmp_path / "b.pcd", pts)
    code, out, _ = run(capsys, "predict", "--checkpoint", str(tiny_run / "best.pt"),
                       str(tmp_path / "a.npy"), str(tmp_path / "b.pcd"), "--json")
    lines = [json.loads(x) for x in out.splitlines()]
    assert code == 0 and len(lines) == 2
    assert lines[0]["label"] == lines[1]["label"]  # same cloud, two formats


def test_predict_real_modelnet10_pcd(capsys, tiny_run, modelnet10):
    f = sorted((modelnet10 / "chair" / "train").glob("*.pcd"))[0]
    code, out, _ = run(capsys, "predict", "--checkpoint", str(tiny_run / "best.pt"), str(f))
    assert code == 0 and out.startswith(str(f))
    assert 0.0 <= float(out.split("\t")[2]) <= 1.0


def test_bad_files_give_exit_2_naming_the_file(capsys, tiny_run, tmp_path):
    (tmp_path / "empty.pcd").write_bytes(b"")
    good = tmp_path / "ok.pcd"
    write_pcd(good, np.random.default_rng(0).random((200, 3)))
    (tmp_path / "trunc.pcd").write_bytes(good.read_bytes()[:-100])
    nan = np.random.default_rng(0).random((200, 3)).astype(np.float32)
    nan[5, 1] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    (tmp_path / "few.txt").write_text("0 0 0\n1 1 1\n")
    for name in ("empty.pcd", "trunc.pcd", "nan.npy", "missing.ply", "few.txt"):
        code, out, err = run(capsys, "predict", "--checkpoint", str(tiny_run / "best.pt"), str(tmp_path / name))
        assert code == 2 and name in err and "Traceback" not in err, (name, err)


def test_cli_errors_exit_2(capsys, tmp_path):
    code, _, err = run(capsys, "info", "nope")
    assert code == 2 and "unknown preset" in err
    code, _, err = run(capsys, "eval", "--checkpoint", str(tmp_path / "none.pt"))
    assert code == 2 and "none.pt" in err
    code, _, err = run(capsys, "train", "--out", str(tmp_path), "train.epochs")
    assert code == 2 and "key=value" in err
    code, _, err = run(capsys, "train", "--out", str(tmp_path), "--data", "folder:" + str(tmp_path / "nothing"))
    assert code == 2 and "does not exist" in err


def test_train_on_folder_tree(capsys, tmp_path):
    from conftest import TINY
    from pointenet.data.synthetic import make_sample

    for i in range(40):
        pts, label = make_sample(i, "train", 200)
        d = tmp_path / "data" / f"class{label % 3}" / ("test" if i % 5 == 0 else "train")
        d.mkdir(parents=True, exist_ok=True)
        np.save(d / f"s{i}.npy", pts)
    code, out, _ = run(capsys, "train", "--data", f"folder:{tmp_path / 'data'}", "--out", str(tmp_path / "run"),
                       "--no-progress", "--json", *TINY, "train.batch_size=8")
    metrics = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and "test_oa" in metrics
    ckpt_classes = __import__("torch").load(tmp_path / "run" / "best.pt", weights_only=True)["classes"]
    assert ckpt_classes == ["class0", "class1", "class2"]


TINY_SEG = ["model.num_points=128", "data.num_points=128", "model.embed_dim=12", "model.k=8",
            "model.reducers=[4,4]", "model.dim_expansion=[2,2]", "model.blocks=[1,1]",
            "model.surface_neighbours=[8,null]", "model.decoder_dims=[24,16]", "model.decoder_blocks=[1,1]",
            "data.train_size=32", "data.val_size=8", "data.test_size=8", "train.batch_size=8", "train.epochs=1"]


def test_partseg_train_eval_predict_on_synthetic_parts(capsys, tmp_path):
    out = tmp_path / "seg"
    code, text, err = run(capsys, "train", "--preset", "synthetic-parts", "--out", str(out), "--no-progress",
                          "--json", *TINY_SEG)
    metrics = json.loads(text.strip().splitlines()[-1])
    assert code == 0, err
    assert metrics["task"] == "partseg" and 0.0 <= metrics["test_inst_miou"] <= 1.0
    for protocol in ("pointnet2", "release"):
        code, text, _ = run(capsys, "eval", "--checkpoint", str(out / "best.pt"), "--protocol", protocol, "--json")
        res = json.loads(text)
        assert code == 0 and res["protocol"] == protocol and 0.0 <= res["inst_miou"] <= 1.0
    code, text, _ = run(capsys, "eval", "--checkpoint", str(out / "best.pt"), "--json")
    assert json.loads(text)["inst_miou"] == pytest.approx(metrics["test_inst_miou"])
    from pointenet.data.synthetic_parts import make_part_sample

    pts, seg, cat = make_part_sample(0, "test", 128)
    np.save(tmp_path / "obj.npy", pts)
    name = ["table", "lamp", "mushroom", "rocket"][cat]
    code, text, _ = run(capsys, "predict", "--checkpoint", str(out / "best.pt"), str(tmp_path / "obj.npy"),
                        "--category", name, "--save-labels", str(tmp_path / "labels"), "--json",
                        "--columns", "xyz+normals")
    line = json.loads(text)
    labels = np.loadtxt(line["labels"], dtype=int)
    parts = {0: [0, 1], 1: [2, 3, 4], 2: [5, 6], 3: [7, 8, 9]}[cat]
    assert code == 0 and len(labels) == 128 and set(labels) <= set(parts)
    assert sum(line["parts"].values()) == 128
    code, _, err = run(capsys, "predict", "--checkpoint", str(out / "best.pt"), str(tmp_path / "obj.npy"))
    assert code == 2 and "--category" in err
    for cols in ([], ["--columns", "xyz+rgb"], ["--columns", "xyz+nrm"]):  # columns 3:6 not normals: refused
        code, _, err = run(capsys, "predict", "--checkpoint", str(out / "best.pt"), str(tmp_path / "obj.npy"),
                           "--category", name, *cols)
        assert code == 2 and "--columns" in err and "Traceback" not in err, err
    if __import__("importlib").util.find_spec("matplotlib"):
        code, text, _ = run(capsys, "eval", "--checkpoint", str(out / "best.pt"), "--plots", str(tmp_path / "r"),
                            "--per-class", "--json")
        res = json.loads(text)
        assert code == 0 and len(res["plots"]) == 4 and set(res["per_class"]) <= {"table", "lamp", "mushroom", "rocket"}


def test_point_nn_baseline_through_train_and_eval(capsys, tmp_path):
    out = tmp_path / "pnn"
    overrides = ["model.num_points=128", "data.num_points=128", "model.num_stages=3", "model.k=8",
                 "model.embed_dim=12", "data.train_size=96", "data.val_size=24", "data.test_size=48",
                 "train.gamma_grid=null"]  # 24 validation shapes are too few to choose gamma on
    code, text, err = run(capsys, "train", "--preset", "pointnn-synthetic", "--out", str(out), "--no-progress",
                          "--json", *overrides)
    metrics = json.loads(text.strip().splitlines()[-1])
    assert code == 0, err
    assert metrics["params"] == 0 and metrics["test_oa"] > 2 / 12  # training-free, still above chance
    code, text, _ = run(capsys, "eval", "--checkpoint", str(out / "best.pt"), "--json")
    assert code == 0 and json.loads(text)["oa"] == pytest.approx(metrics["test_oa"])


def test_eval_per_class_and_plots(capsys, tiny_run, tmp_path):
    pytest.importorskip("matplotlib")
    code, text, _ = run(capsys, "eval", "--checkpoint", str(tiny_run / "best.pt"), "--per-class",
                        "--plots", str(tmp_path / "fig"), "--json")
    res = json.loads(text)
    assert code == 0 and len(res["per_class"]) == 12
    present = [v for v in res["per_class"].values() if v is not None]
    assert all(0.0 <= v <= 1.0 for v in present)
    assert (tmp_path / "fig" / "confusion.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tiny_run / "curves.png").is_file()


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_matches_eager_with_another_batch_size(capsys, tiny_run, tmp_path, fmt):
    import torch

    from pointenet.engine.checkpoint import load_checkpoint, model_from_checkpoint

    if fmt == "onnx":
        pytest.importorskip("onnx")
        ort = pytest.importorskip("onnxruntime")
    out = tmp_path / ("m.onnx" if fmt == "onnx" else "m.pt")
    code, _, err = run(capsys, "export", "--checkpoint", str(tiny_run / "best.pt"), "--format", fmt, "--out", str(out))
    assert code == 0, err
    model = model_from_checkpoint(load_checkpoint(tiny_run / "best.pt"))
    x = torch.rand(3, model.num_points, 3, generator=torch.Generator().manual_seed(5))  # exported with batch 2
    with torch.no_grad():
        eager = model(x).numpy()
        if fmt == "onnx":
            got = ort.InferenceSession(str(out)).run(None, {"points": x.numpy()})[0]
        else:
            got = torch.jit.load(str(out))(x).numpy()
    assert np.abs(got - eager).max() <= 1e-4 * max(1.0, np.abs(eager).max())


def _exported_matches_eager(tmp_path, fmt: str, preset: str, task: str, channels: int) -> None:
    """``preset`` (random weights) exported at batch 2 against eager at batches 1 and 3."""
    import warnings

    import torch

    from pointenet.cli.export import export
    from pointenet.models import create_model

    if fmt == "onnx":
        pytest.importorskip("onnx")
        ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = create_model(preset=preset).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = export(model, task, fmt, tmp_path / ("m.onnx" if fmt == "onnx" else "m.pt"))
    session = ort.InferenceSession(str(out)) if fmt == "onnx" else torch.jit.load(str(out))
    for batch in (1, 3):
        g = torch.Generator().manual_seed(batch)
        inputs = (torch.rand(batch, model.num_points, channels, generator=g),)
        if task == "partseg":
            inputs += (torch.randint(0, model.num_categories, (batch,), generator=g),)
        with torch.no_grad():
            eager = model(*inputs).numpy()
            if fmt == "onnx":
                got = session.run(None, dict(zip(["points", "category"], (t.numpy() for t in inputs))))[0]
            else:
                got = session(*inputs).numpy()
        assert got.shape == eager.shape
        assert np.abs(got - eager).max() <= 1e-4 * max(1.0, np.abs(eager).max())


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_exported_modelnet40_runs_at_batch_one_and_three(tmp_path, fmt):
    """The full-size preset (1024 points: kNN in several query blocks, which the tiny model of
    the test above never reaches)."""
    _exported_matches_eager(tmp_path, fmt, "modelnet40", "classification", 3)


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_exported_part_segmenter_runs_at_batch_one_and_three(tmp_path, fmt):
    """Part segmentation: points with normals and a category id per shape, per-point logits."""
    _exported_matches_eager(tmp_path, fmt, "synthetic-parts", "partseg", 6)


def _shipped_or_skip():
    from pointenet.engine.checkpoint import shipped_models

    if "modelnet10" not in shipped_models():
        pytest.skip("no shipped modelnet10 weights in this checkout")


def test_shipped_modelnet10_predicts_out_of_the_box(capsys, tmp_path):
    _shipped_or_skip()
    from pointenet.data.synthetic import make_sample

    pts, _ = make_sample(0, "test", 600)
    np.save(tmp_path / "x.npy", pts)
    code, text, err = run(capsys, "predict", "--model", "modelnet10", str(tmp_path / "x.npy"), "--json")
    line = json.loads(text)
    assert code == 0, err
    assert line["label"] in ["bathtub", "bed", "chair", "desk", "dresser", "monitor", "night_stand", "sofa",
                             "table", "toilet"]


# How far below its own recorded validation OA the shipped model may score on the same shapes:
# the figure is recomputed here from the same files and weights, so only a change in the
# evaluation path (reading, resampling, normalisation, the network) can move it; 0.03 is 12 of
# the 399 shapes.
#: The shipped model's OA on the first 20 training shapes of each class must stay above this
#: (measured: 0.960; it does not memorise its training shapes: label smoothing 0.2, strong
#: scaling). A broken checkpoint, class order or preprocessing scores far below; chance is 0.1.
SHIPPED_TRAIN_OA = 0.90


def test_shipped_modelnet10_is_the_card_s_final_model_and_scores_its_training_shapes(capsys, modelnet10,
                                                                                      tmp_path):
    """The shipped weights are the model card's final model (every training shape, no validation
    split, the last of the fixed epoch count the card gives), and ``eval --model modelnet10`` on 20 shapes of each
    class of the training tree (read through a ``<class>/test`` tree of links) scores them as a
    model trained on them does."""
    _shipped_or_skip()
    from pathlib import Path

    from pointenet.engine.checkpoint import open_model

    _, ckpt, _ = open_model(None, "modelnet10")
    cfg = ckpt["config"]
    epochs = cfg["train"]["epochs"]
    assert cfg["data"].get("val_fraction") == 0 and ckpt["best"]["epoch"] == epochs
    card = (Path(__file__).resolve().parents[1] / "docs" / "model-cards" / "modelnet10.md").read_text()
    assert "all 3,991 training shapes" in card and f"over a fixed {epochs} epochs" in card
    classes = sorted(d.name for d in modelnet10.iterdir() if d.is_dir())
    assert list(ckpt["classes"]) == classes
    for name in classes:
        (tmp_path / name / "test").mkdir(parents=True)
        for f in sorted((modelnet10 / name / "train").iterdir())[:20]:
            (tmp_path / name / "test" / f.name).symlink_to(f)
    code, text, err = run(capsys, "eval", "--model", "modelnet10", "--data", f"folder:{tmp_path}", "--split", "test",
                          "--json")
    res = json.loads(text)
    assert code == 0, err
    assert res["samples"] == 20 * len(classes)
    assert res["oa"] >= SHIPPED_TRAIN_OA, res


# ------------------------------------------------------------------ a run folder is not overwritten


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


#: A detection job of seconds (the det-sim preset on 1,024-point frames, 2 training frames, 1 epoch).
TINY_DET = ["data.num_points=1024", "data.train_size=2", "data.val_size=1", "data.test_size=1", "data.cache=null",
            "train.epochs=1", "train.batch_size=2"]


@pytest.mark.parametrize("command", [["train"], ["detect", "train"]])
def test_train_refuses_an_out_that_holds_a_run(capsys, tiny_run, command):
    """A second ``train`` into the same folder (``make run`` twice) changes nothing and says how
    to go on: resume, overwrite on purpose, or another folder."""
    from conftest import TINY

    before = _snapshot(tiny_run)
    extra = TINY if command == ["train"] else TINY_DET
    code, _, err = run(capsys, *command, "--out", str(tiny_run), "--no-progress", *extra)
    assert code == 2 and str(tiny_run) in err and "--resume" in err and "--overwrite" in err, err
    assert _snapshot(tiny_run) == before


def test_make_run_twice_refuses_the_second_time(capsys, tmp_path, monkeypatch):
    """``make run`` is ``pointenet train`` with no --out: ``runs/synthetic`` under the working folder."""
    from conftest import TINY

    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "runs" / "synthetic"
    run_dir.mkdir(parents=True)
    (run_dir / "log.csv").write_text("epoch,lr\n1,0.1\n")
    code, _, err = run(capsys, "train", "--no-progress", *TINY)
    assert code == 2 and "runs/synthetic" in err and "--overwrite" in err
    assert (run_dir / "log.csv").read_text() == "epoch,lr\n1,0.1\n" and len(list(run_dir.iterdir())) == 1


def test_overwrite_replaces_the_run_files_only(capsys, tmp_path):
    from conftest import TINY

    out = tmp_path / "run"
    out.mkdir()
    for name in ("config.yaml", "log.csv", "best.pt"):
        (out / name).write_text("old")
    (out / "metrics.json").write_text('{"old": 1}')
    (out / "notes.txt").write_text("mine")
    code, text, err = run(capsys, "train", "--out", str(out), "--overwrite", "--no-progress", "--json",
                          *TINY, "train.epochs=1")
    assert code == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    assert "old" not in metrics and metrics["epochs"] == 1
    assert len((out / "log.csv").read_text().splitlines()) == 2  # header and the one new epoch
    assert (out / "notes.txt").read_text() == "mine"
    with pytest.raises(SystemExit) as stop:  # argparse: one or the other
        main(["train", "--out", str(out), "--overwrite", "--resume"])
    assert stop.value.code == 2 and "not allowed" in capsys.readouterr().err


def test_resume_of_a_finished_run_is_not_refused(capsys, tiny_run):
    """``--resume`` continues the run in --out (here: already at its last epoch, so it only
    re-evaluates best.pt and writes the same metrics)."""
    from conftest import TINY

    metrics = json.loads((tiny_run / "metrics.json").read_text())
    code, text, err = run(capsys, "train", "--out", str(tiny_run), "--resume", "--no-progress", "--json", *TINY)
    assert code == 0, err
    assert json.loads(text.strip().splitlines()[-1])["test_oa"] == pytest.approx(metrics["test_oa"])


# --------------------------------------------------------------------------- strict config keys


@pytest.mark.parametrize("command,job,override,named", [
    (["train"], "cls", "train.epoch=3", "train.epochs"),
    (["train"], "cls", "data.num_point=64", "data.num_points"),
    (["train", "--preset", "synthetic-parts"], "seg", "model.decoder_dim=[8,8]", "model.decoder_dims"),
    (["detect", "train"], "det", "train.rotate_rang=0.5", "train.rotate_range"),
])
def test_config_typos_exit_2_naming_the_key(capsys, tmp_path, command, job, override, named):
    """The typo comes last, after a tiny job's overrides (on code without the check, the tiny
    job trains in seconds and exits 0)."""
    from conftest import TINY

    tiny = {"cls": TINY, "seg": TINY_SEG, "det": TINY_DET}[job]
    code, _, err = run(capsys, *command, "--out", str(tmp_path / "run"), "--no-progress", *tiny, override)
    assert code == 2 and named in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- malformed checkpoints


def _malformed(tiny_run, tmp_path, kind: str):
    """A copy of the tiny run's best.pt with one defect; returns ``(path, what the message must name)``."""
    import torch

    from pointenet.engine.checkpoint import load_checkpoint

    path = tmp_path / f"{kind}.pt"
    if kind == "not_torch":
        path.write_text("this is not a checkpoint\n")
        return path, "cannot be read"
    ckpt = load_checkpoint(tiny_run / "best.pt")
    if kind == "no_model_config":
        del ckpt["model_config"]
    elif kind == "no_weights":
        del ckpt["model"]
    elif kind == "no_format":
        del ckpt["format"]
    elif kind == "wrong_format":
        ckpt["format"] = "someone-elses-v3"
    elif kind == "no_classes":
        del ckpt["classes"]
    elif kind == "no_config":
        del ckpt["config"]
    elif kind == "mismatched":
        key = next(k for k, v in ckpt["model"].items() if v.dim() == 2)
        ckpt["model"][key] = ckpt["model"][key][:, :-1]
    torch.save(ckpt, path)
    named = {"no_model_config": "model_config", "no_weights": "'model'", "no_format": "no format tag",
             "wrong_format": "someone-elses-v3", "no_classes": "classes", "no_config": "'config'",
             "mismatched": "do not fit"}[kind]
    return path, named


KINDS = ["not_torch", "no_model_config", "no_weights", "no_format", "wrong_format", "no_classes", "no_config",
         "mismatched"]


@pytest.mark.parametrize("kind", KINDS)
def test_malformed_checkpoints_exit_2_naming_file_and_defect(capsys, tiny_run, tmp_path, kind):
    """eval, predict, export and detect predict: exit 2, the file and what is wrong, no traceback."""
    path, named = _malformed(tiny_run, tmp_path, kind)
    np.save(tmp_path / "x.npy", np.random.default_rng(0).random((200, 3)).astype(np.float32))
    commands = [["eval", "--checkpoint", str(path)],
                ["predict", "--checkpoint", str(path), str(tmp_path / "x.npy")],
                ["export", "--checkpoint", str(path), "--format", "torchscript", "--out", str(tmp_path / "m.pt")],
                ["detect", "predict", "--checkpoint", str(path), "--out", str(tmp_path / "pred")]]
    for argv in commands:
        if argv[0] == "detect" and kind in ("mismatched", "no_classes"):
            continue  # a sound classification checkpoint: refused as not a detector (below)
        code, _, err = run(capsys, *argv)
        assert code == 2 and str(path) in err and named in err.replace(str(path), "") and "Traceback" not in err, \
            (argv, err)


@pytest.mark.parametrize("kind", ["not_torch", "no_model_config", "wrong_format", "mismatched", "no_rng"])
def test_resume_from_a_malformed_checkpoint_exits_2(capsys, tiny_run, tmp_path, kind):
    import torch

    from conftest import TINY
    from pointenet.engine.checkpoint import load_checkpoint

    if kind == "no_rng":
        path, named = tmp_path / "no_rng.pt", "'rng'"
        ckpt = load_checkpoint(tiny_run / "last.pt")
        del ckpt["rng"]
        torch.save(ckpt, path)
    else:
        path, named = _malformed(tiny_run, tmp_path, kind)
        if kind == "mismatched":
            named = "does not fit"
    code, _, err = run(capsys, "train", "--out", str(tmp_path / "run"), "--resume", str(path), "--no-progress", *TINY)
    assert code == 2 and str(path) in err and named in err.replace(str(path), "") and "Traceback" not in err, err


def test_detect_predict_refuses_a_classification_checkpoint(capsys, tiny_run, tmp_path):
    code, _, err = run(capsys, "detect", "predict", "--checkpoint", str(tiny_run / "best.pt"), "--out",
                       str(tmp_path / "pred"))
    assert code == 2 and "not a detection checkpoint" in err
