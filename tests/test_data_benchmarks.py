"""Benchmark data loaders (ModelNet40 h5 / normal_resampled, ScanObjectNN) on tiny fixture files."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pointenet.data import scanobjectnn as sonn
from pointenet.data.io import PointFileError
from pointenet.data.modelnet import ModelNet40H5, ModelNet40Normal
from pointenet.data.scanobjectnn import SCANOBJECTNN_CLASSES, ScanObjectNN
from pointenet.data.transforms import normalize_unit_sphere
from pointenet.ops.fps import farthest_point_sample

H5_CLASSES = ["airplane", "bathtub", "bed"]


def write_h5(path: Path, data=None, label=None, **extra) -> Path:
    h5py = pytest.importorskip("h5py")
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        if data is not None:
            f.create_dataset("data", data=data)
        if label is not None:
            f.create_dataset("label", data=label)
        for key, value in extra.items():
            f.create_dataset(key, data=value)
    return path


def clouds(rng, m, p=64, offset=0.0):
    return (rng.normal(size=(m, p, 3)) * 3 + 5 + offset).astype(np.float32)


def keys(ds) -> set:
    return {ds.data[i].tobytes() for i in range(len(ds))}


# ----------------------------------------------------------------------------- ModelNet40 h5


@pytest.fixture
def mn_h5(tmp_path):
    pytest.importorskip("h5py")
    rng = np.random.default_rng(1)
    root = tmp_path / "modelnet40_ply_hdf5_2048"
    root.mkdir()
    (root / "shape_names.txt").write_text("\n".join(H5_CLASSES) + "\n")
    (root / "train_files.txt").write_text("data/modelnet40_ply_hdf5_2048/ply_data_train0.h5\n")
    lab = lambda m: (np.arange(m) % 3).astype(np.uint8)[:, None]  # noqa: E731
    write_h5(root / "ply_data_train0.h5", clouds(rng, 18), lab(18))
    write_h5(root / "ply_data_train1.h5", clouds(rng, 12), lab(12))
    write_h5(root / "ply_data_test0.h5", clouds(rng, 6), lab(6))
    return root


def test_h5_items_lengths_and_normalisation(mn_h5):
    train, val, test = (ModelNet40H5(mn_h5, s, num_points=32) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (27, 3, 6)
    assert train.classes == H5_CLASSES and train.num_classes == 3
    item = test[4]
    assert item["points"].shape == (32, 3) and item["points"].dtype == torch.float32
    assert item["label"].dtype == torch.int64 and item["label"].dim() == 0 and int(item["label"]) == 1
    import h5py

    with h5py.File(mn_h5 / "ply_data_test0.h5") as f:
        raw = f["data"][4]
    np.testing.assert_allclose(item["points"].numpy(), normalize_unit_sphere(raw[:32]), atol=1e-6)
    pts = item["points"].numpy()
    assert abs(np.linalg.norm(pts, axis=1).max() - 1) < 1e-5 and np.abs(pts.mean(0)).max() < 1e-5


def test_h5_val_carving(mn_h5):
    train, val = ModelNet40H5(mn_h5, "train", 32), ModelNet40H5(mn_h5, "val", 32)
    assert keys(train).isdisjoint(keys(val))
    full = ModelNet40H5(mn_h5, "train", 32, val_fraction=0.0)
    assert keys(train) | keys(val) == keys(full) and len(full) == 30
    assert sorted(val.labels.tolist()) == [0, 1, 2]  # one per class
    assert keys(ModelNet40H5(mn_h5, "val", 32)) == keys(val)


@pytest.mark.parametrize("case", ["no_root", "no_names", "no_h5", "no_label", "bad_label", "garbage"])
def test_h5_malformed(mn_h5, tmp_path, case):
    split, named = "train", mn_h5.name
    if case == "no_root":
        root, named = tmp_path / "nope", "nope"
    else:
        root = mn_h5
    if case == "no_names":
        (root / "shape_names.txt").unlink()
        named = "shape_names.txt"
    elif case == "no_h5":
        (root / "ply_data_test0.h5").unlink()
        split, named = "test", "ply_data_test"
    elif case == "no_label":
        write_h5(root / "ply_data_test0.h5", clouds(np.random.default_rng(0), 4))
        split, named = "test", "ply_data_test0.h5"
    elif case == "bad_label":
        bad = np.full((4, 1), 3, np.uint8)
        write_h5(root / "ply_data_train1.h5", clouds(np.random.default_rng(0), 4), bad)
        named = "ply_data_train1.h5"
    elif case == "garbage":
        (root / "ply_data_test0.h5").write_bytes(b"not hdf5 at all")
        split, named = "test", "ply_data_test0.h5"
    with pytest.raises(ValueError, match=named) as info:
        ModelNet40H5(root, split, 32)
    if case == "no_label":
        assert isinstance(info.value, PointFileError) and "'label'" in str(info.value)
    if case in ("no_root", "no_h5"):
        assert "shape_names.txt" in str(info.value) and "ply_data_train" in str(info.value)


def test_h5_too_few_points_and_bad_args(mn_h5):
    with pytest.raises(ValueError, match="fewer than num_points"):
        ModelNet40H5(mn_h5, "test", 65)
    with pytest.raises(ValueError, match="split"):
        ModelNet40H5(mn_h5, "valid")


def test_missing_h5py_message(mn_h5, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"pip install 'pointenet\[h5\]'"):
        ModelNet40H5(mn_h5, "test", 32)


# ----------------------------------------------------------------------------- normal_resampled

NORMAL_CLASSES = ["airplane", "night_stand", "chair"]


def write_shape(root: Path, sid: str, rng, rows=40) -> np.ndarray:
    cls = sid.rsplit("_", 1)[0]
    xyz = rng.normal(size=(rows, 3)) * 2 + 3
    nrm = rng.normal(size=(rows, 3))
    table = np.concatenate([xyz, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)], 1).astype(np.float32)
    (root / cls).mkdir(parents=True, exist_ok=True)
    np.savetxt(root / cls / f"{sid}.txt", table, fmt="%.6f", delimiter=",")
    return table


@pytest.fixture
def mn_normal(tmp_path):
    rng = np.random.default_rng(2)
    root = tmp_path / "modelnet40_normal_resampled"
    root.mkdir()
    (root / "modelnet40_shape_names.txt").write_text("\n".join(NORMAL_CLASSES) + "\n")
    train = [f"{c}_{k:04d}" for c in NORMAL_CLASSES for k in range(1, 11)]
    test = [f"{c}_{k:04d}" for c in NORMAL_CLASSES for k in range(11, 13)]
    for sid in train + test:
        write_shape(root, sid, rng)
    (root / "modelnet40_train.txt").write_text("\n".join(train) + "\n")
    (root / "modelnet40_test.txt").write_text("\n".join(test) + "\n")
    return root


def test_normal_items_and_normals(mn_normal):
    ds = ModelNet40Normal(mn_normal, "test", num_points=16)
    assert len(ds) == 6 and ds.classes == NORMAL_CLASSES and ds.num_classes == 3 and ds.prefix == "modelnet40"
    item = ds[2]  # night_stand_0011: the class keeps its underscore
    assert int(item["label"]) == 1 and item["label"].dtype == torch.int64
    assert item["points"].shape == (16, 3) and item["points"].dtype == torch.float32
    table = np.loadtxt(mn_normal / "night_stand" / "night_stand_0011.txt", delimiter=",", dtype=np.float32)
    np.testing.assert_allclose(item["points"].numpy(), normalize_unit_sphere(table[:16, :3]), atol=1e-5)
    with_n = ModelNet40Normal(mn_normal, "test", 16, use_normals=True)[2]["points"].numpy()
    assert with_n.shape == (16, 6)
    np.testing.assert_allclose(with_n[:, 3:], table[:16, 3:], atol=1e-6)
    np.testing.assert_allclose(with_n[:, :3], item["points"].numpy(), atol=1e-6)
    assert abs(np.linalg.norm(with_n[:, :3], axis=1).max() - 1) < 1e-5


def test_normal_fps(mn_normal):
    pts = ModelNet40Normal(mn_normal, "test", 16, use_normals=True, fps=True)[0]["points"].numpy()
    table = np.loadtxt(mn_normal / "airplane" / "airplane_0011.txt", delimiter=",", dtype=np.float32)
    idx = farthest_point_sample(torch.from_numpy(table[None, :, :3]), 16, 0)[0].numpy()
    np.testing.assert_allclose(pts, normalize_unit_sphere(table[idx]), atol=1e-5)


def test_normal_val_carving(mn_normal):
    train, val = ModelNet40Normal(mn_normal, "train", 16), ModelNet40Normal(mn_normal, "val", 16)
    full = ModelNet40Normal(mn_normal, "train", 16, val_fraction=0)
    a, b = {p for p, _ in train.items}, {p for p, _ in val.items}
    assert a.isdisjoint(b) and a | b == {p for p, _ in full.items} and len(full) == 30
    assert sorted(lab for _, lab in val.items) == [0, 1, 2]
    assert ModelNet40Normal(mn_normal, "val", 16).items == val.items


def test_normal_modelnet10_prefix(mn_normal, tmp_path):
    (mn_normal / "modelnet10_shape_names.txt").write_text("chair\nnight_stand\n")
    (mn_normal / "modelnet10_train.txt").write_text("chair_0001\nnight_stand_0001\n")
    (mn_normal / "modelnet10_test.txt").write_text("chair_0011\n")
    assert ModelNet40Normal(mn_normal, "test", 16).num_classes == 3  # modelnet40 preferred
    ds = ModelNet40Normal(mn_normal, "test", 16, prefix="modelnet10")
    assert ds.classes == ["chair", "night_stand"] and len(ds) == 1 and int(ds[0]["label"]) == 0
    for name in ("shape_names", "train", "test"):
        (mn_normal / f"modelnet40_{name}.txt").unlink()
    assert ModelNet40Normal(mn_normal, "test", 16).prefix == "modelnet10"


def test_normal_malformed(mn_normal, tmp_path):
    with pytest.raises(ValueError, match="nope.*modelnet40_shape_names.txt"):
        ModelNet40Normal(tmp_path / "nope", "train")
    (mn_normal / "chair" / "chair_0012.txt").unlink()
    with pytest.raises(PointFileError, match="chair_0012.txt.*modelnet40_test.txt"):
        ModelNet40Normal(mn_normal, "test", 16)
    (mn_normal / "modelnet40_train.txt").write_text("airplane_0001\nsofa_0001\n")
    with pytest.raises(ValueError, match="modelnet40_train.txt line 2.*sofa_0001"):
        ModelNet40Normal(mn_normal, "train", 16)
    (mn_normal / "modelnet40_train.txt").unlink()
    with pytest.raises(ValueError, match="modelnet40_train.txt: no such file.*modelnet40_test.txt"):
        ModelNet40Normal(mn_normal, "val", 16)
    (mn_normal / "modelnet40_shape_names.txt").unlink()
    with pytest.raises(ValueError, match="neither modelnet40_shape_names.txt nor modelnet10"):
        ModelNet40Normal(mn_normal, "test", 16)


def test_normal_truncated_files(mn_normal):
    path = mn_normal / "airplane" / "airplane_0011.txt"
    text = path.read_text()
    path.write_text(text[: len(text) // 2].rsplit(",", 2)[0])  # cut mid-row
    ds = ModelNet40Normal(mn_normal, "test", 16)
    with pytest.raises(PointFileError, match="airplane_0011.txt"):
        ds[0]
    path.write_text("\n".join(text.splitlines()[:10]) + "\n")  # too few rows
    with pytest.raises(PointFileError, match="airplane_0011.txt.*fewer than num_points"):
        ds[0]
    np.savetxt(path, np.ones((20, 3)), delimiter=",")
    with pytest.raises(PointFileError, match="airplane_0011.txt.*no normals"):
        ModelNet40Normal(mn_normal, "test", 16, use_normals=True)[0]


# ----------------------------------------------------------------------------- ScanObjectNN

SO_FILES = {("main_split", ""): 0.0, ("main_split", "_augmentedrot_scale75"): 100.0,
            ("main_split_nobg", ""): 200.0, ("main_split_nobg", "_augmentedrot_scale75"): 300.0}


@pytest.fixture
def so_root(tmp_path):
    """Every official file; the points of each are offset by a distinct constant to tell them apart."""
    pytest.importorskip("h5py")
    rng = np.random.default_rng(3)
    root = tmp_path / "h5_files"
    for (folder, suffix), offset in SO_FILES.items():
        for stem, m in (("training", 30), ("test", 9)):
            data = (rng.uniform(-1, 1, size=(m, 64, 3)) * 0.1 + offset).astype(np.float32)
            labels = (np.arange(m) % 15).astype(np.int32)
            write_h5(root / folder / f"{stem}_objectdataset{suffix}.h5", data, labels)
    return root


def h5_data(path: Path) -> np.ndarray:
    import h5py

    with h5py.File(path) as f:
        return f["data"][()]


@pytest.mark.parametrize("variant,background,offset", [
    ("OBJ_ONLY", True, 200.0), ("OBJ_BG", True, 0.0),
    ("PB_T50_RS", True, 100.0), ("PB_T50_RS", False, 300.0)])
def test_scanobjectnn_variants(so_root, variant, background, offset):
    ds = ScanObjectNN(so_root, "test", 16, variant=variant, background=background, cache=False)
    assert len(ds) == 9 and ds.classes == list(SCANOBJECTNN_CLASSES) and ds.num_classes == 15
    item = ds[3]
    assert item["points"].shape == (16, 3) and item["points"].dtype == torch.float32
    assert item["label"].dtype == torch.int64 and item["label"].dim() == 0 and int(item["label"]) == 3
    assert abs(float(item["points"].mean()) - offset) < 0.2  # as stored: no normalisation


def test_scanobjectnn_classes():
    assert SCANOBJECTNN_CLASSES[:3] == ("bag", "bin", "box") and SCANOBJECTNN_CLASSES[-1] == "toilet"
    assert len(SCANOBJECTNN_CLASSES) == 15


def test_scanobjectnn_train_random_subsets(so_root):
    ds = ScanObjectNN(so_root, "train", 16)
    assert ds.epoch == 0 and ds.picks is None
    a, b = ds[5]["points"].numpy(), ds[5]["points"].numpy()
    np.testing.assert_array_equal(a, b)
    rows = {r.tobytes() for r in ds.data[5]}
    assert all(r.tobytes() in rows for r in a) and len({r.tobytes() for r in a}) == 16
    ds.epoch = 1
    assert not np.array_equal(ds[5]["points"].numpy(), a)
    ds.epoch = 0
    np.testing.assert_array_equal(ScanObjectNN(so_root, "train", 16)[5]["points"].numpy(), a)


def test_scanobjectnn_val_carving(so_root):
    train = ScanObjectNN(so_root, "train", 16, val_fraction=0.5)
    val = ScanObjectNN(so_root, "val", 16, val_fraction=0.5)
    full = ScanObjectNN(so_root, "train", 16, val_fraction=0.0)
    assert keys(train).isdisjoint(keys(val)) and keys(train) | keys(val) == keys(full) and len(full) == 30
    assert len(val) == 15 and sorted(val.labels.tolist()) == list(range(15))  # one of two per class
    assert keys(ScanObjectNN(so_root, "val", 16, val_fraction=0.5)) == keys(val)
    assert val.picks.shape == (15, 16) and val.cache_file is None  # val: FPS in memory only
    assert not list((so_root / "main_split").glob("*.npy"))


def test_scanobjectnn_fps_cache(so_root, monkeypatch):
    calls = []

    def counting(xyz, n, start_idx=0, **kw):
        calls.append(len(xyz))
        return farthest_point_sample(xyz, n, start_idx, **kw)

    monkeypatch.setattr(sonn, "farthest_point_sample", counting)
    monkeypatch.setattr(sonn, "FPS_BATCH", 4)
    h5 = so_root / "main_split" / "test_objectdataset_augmentedrot_scale75.h5"
    cache = h5.with_name("test_objectdataset_augmentedrot_scale75_fps16.npy")
    first = ScanObjectNN(so_root, "test", 16)
    assert calls == [4, 4, 1] and cache.is_file() and first.cache_file == cache
    expected = farthest_point_sample(torch.from_numpy(h5_data(h5)), 16, 0).numpy()
    np.testing.assert_array_equal(np.load(cache), expected)
    np.testing.assert_array_equal(first[7]["points"].numpy(), h5_data(h5)[7, expected[7]])
    calls.clear()
    second = ScanObjectNN(so_root, "test", 16)
    assert calls == [] and second.cache_file == cache
    np.testing.assert_array_equal(second[7]["points"].numpy(), first[7]["points"].numpy())
    ScanObjectNN(so_root, "test", 8)  # another size: another file
    assert calls and h5.with_name("test_objectdataset_augmentedrot_scale75_fps8.npy").is_file()
    calls.clear()
    np.save(cache, np.zeros((3, 16), dtype=np.int64))  # wrong shape: recomputed and rewritten
    ScanObjectNN(so_root, "test", 16)
    assert calls and np.array_equal(np.load(cache), expected)
    calls.clear()
    ScanObjectNN(so_root, "test", 16, cache=False)
    assert calls


def test_scanobjectnn_unwritable_folder(so_root, monkeypatch):
    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(sonn.os, "replace", refuse)
    ds = ScanObjectNN(so_root, "test", 16)
    monkeypatch.undo()
    assert ds.cache_file is None and ds.picks.shape == (9, 16)
    assert not [p for p in (so_root / "main_split").iterdir() if p.suffix != ".h5"]
    assert ds[0]["points"].shape == (16, 3)


@pytest.mark.parametrize("case", ["no_root", "no_folder", "no_h5", "no_label", "bad_label", "variant"])
def test_scanobjectnn_malformed(so_root, tmp_path, case):
    root, kwargs = so_root, {}
    if case == "no_root":
        root, named = tmp_path / "nope", "nope"
    elif case == "no_folder":
        for p in (so_root / "main_split_nobg").iterdir():
            p.unlink()
        (so_root / "main_split_nobg").rmdir()
        kwargs, named = {"variant": "OBJ_ONLY"}, "main_split_nobg"
    elif case == "no_h5":
        (so_root / "main_split" / "training_objectdataset.h5").unlink()
        kwargs, named = {"variant": "OBJ_BG"}, "training_objectdataset.h5"
    elif case == "no_label":
        write_h5(so_root / "main_split" / "training_objectdataset_augmentedrot_scale75.h5",
                 np.zeros((4, 64, 3), np.float32))
        named = "training_objectdataset_augmentedrot_scale75.h5.*'label'"
    elif case == "bad_label":
        write_h5(so_root / "main_split" / "training_objectdataset_augmentedrot_scale75.h5",
                 np.zeros((4, 64, 3), np.float32), np.array([0, 1, 15, 2]))
        named = "training_objectdataset_augmentedrot_scale75.h5.*label 15"
    else:
        kwargs, named = {"variant": "PB_T25"}, "variant"
    with pytest.raises(ValueError, match=named) as info:
        ScanObjectNN(root, "train", 16, **kwargs)
    if case in ("no_root", "no_h5"):
        assert "main_split_nobg" in str(info.value) and "test_objectdataset.h5" in str(info.value)


def test_scanobjectnn_too_few_points(so_root):
    with pytest.raises(ValueError, match="test_objectdataset_augmentedrot_scale75.h5.*fewer than num_points"):
        ScanObjectNN(so_root, "test", 65, cache=False)


def test_no_stray_files(so_root):
    ScanObjectNN(so_root, "train", 16)
    assert not [p for p in so_root.rglob("*") if p.is_file() and p.suffix != ".h5"]
