"""The command line: info, train/eval/predict on tiny runs, real PCD files, and bad input."""

import json

import numpy as np
import pytest

from pointenet.cli.main import main
from pointenet.data.io import write_pcd


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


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
                        "--category", name, "--save-labels", str(tmp_path / "labels"), "--json")
    line = json.loads(text)
    labels = np.loadtxt(line["labels"], dtype=int)
    parts = {0: [0, 1], 1: [2, 3, 4], 2: [5, 6], 3: [7, 8, 9]}[cat]
    assert code == 0 and len(labels) == 128 and set(labels) <= set(parts)
    assert sum(line["parts"].values()) == 128
    code, _, err = run(capsys, "predict", "--checkpoint", str(out / "best.pt"), str(tmp_path / "obj.npy"))
    assert code == 2 and "--category" in err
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


def test_shipped_modelnet10_evaluates_a_modelnet10_tree(capsys, tmp_path, modelnet10):
    _shipped_or_skip()
    import shutil

    for cls in sorted(p.name for p in modelnet10.iterdir() if p.is_dir()):
        (tmp_path / cls / "test").mkdir(parents=True)
        for f in sorted((modelnet10 / cls / "train").glob("*.pcd"))[-3:]:
            shutil.copy(f, tmp_path / cls / "test" / f.name)
    code, text, err = run(capsys, "eval", "--model", "modelnet10", "--data", f"folder:{tmp_path}", "--split", "test",
                          "--json")
    res = json.loads(text)
    assert code == 0, err
    assert res["samples"] == 30 and {"oa", "macc"} <= set(res)
    assert res["oa"] > 0.5  # ten classes: chance is 0.1
