"""Tests for the part-segmentation data sets: ShapeNetPart (on a tiny fixture tree) and SyntheticParts."""

import json
import re
import time

import numpy as np
import pytest
import torch

from pointenet.data import synthetic_parts
from pointenet.data.shapenetpart import PART_RANGES, ShapeNetPart
from pointenet.data.synthetic_parts import SyntheticParts, make_part_sample
from pointenet.data.transforms import normalize_unit_sphere

# ------------------------------------------------------------------ ShapeNetPart fixture

SYNSETS = {"Airplane": "02691156", "Bag": "02773838", "Cap": "02954340", "Car": "02958343",
           "Chair": "03001627", "Earphone": "03261776", "Guitar": "03467517", "Knife": "03624134",
           "Lamp": "03636649", "Laptop": "03642806", "Motorbike": "03790512", "Mug": "03797390",
           "Pistol": "03948459", "Rocket": "04099429", "Skateboard": "04225987", "Table": "04379243"}
AIR, CHAIR = SYNSETS["Airplane"], SYNSETS["Chair"]
# (synset, shape id, number of rows); Airplane parts 0-3, Chair parts 12-15.
SHAPES = [(AIR, "a1", 40), (AIR, "a2", 30), (AIR, "a3", 10), (CHAIR, "c1", 35), (CHAIR, "c2", 12),
          (CHAIR, "c3", 20)]
SPLIT_LISTS = {"train": [(AIR, "a1"), (CHAIR, "c1"), (AIR, "a2")], "val": [(CHAIR, "c2")],
               "test": [(AIR, "a3"), (CHAIR, "c3")]}


def _write_shape(path, n, first_part, rng):
    xyz = rng.normal(size=(n, 3)) * 0.3 + 2.0  # off-centre, not in the unit sphere
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    part = first_part + rng.integers(0, 4, size=n)
    np.savetxt(path, np.column_stack([xyz, nrm, part]), fmt="%.6f")


@pytest.fixture
def shapenet(tmp_path):
    """A tree in the official layout: 16 categories listed (shuffled), files for two of them."""
    root = tmp_path / "shapenetcore_partanno_segmentation_benchmark_v0_normal"
    root.mkdir()
    lines = [f"{name}\t{s}" for name, s in SYNSETS.items()]
    (root / "synsetoffset2category.txt").write_text("\n".join(lines[::-1][3:] + lines[::-1][:3]) + "\n")
    rng = np.random.default_rng(0)
    for synset, shape, n in SHAPES:
        (root / synset).mkdir(exist_ok=True)
        _write_shape(root / synset / f"{shape}.txt", n, 0 if synset == AIR else 12, rng)
    (root / "train_test_split").mkdir()
    for split, entries in SPLIT_LISTS.items():
        names = [f"shape_data/{s}/{i}" for s, i in entries]
        (root / "train_test_split" / f"shuffled_{split}_file_list.json").write_text(json.dumps(names))
    return root


def _raw(root, synset, shape):
    table = np.loadtxt(root / synset / f"{shape}.txt")
    return table[:, :6].astype(np.float32), table[:, 6].astype(np.int64)


def test_shapenetpart_categories_and_parts(shapenet):
    ds = ShapeNetPart(shapenet, "train", num_points=16)
    assert ds.categories == sorted(SYNSETS) and ds.num_categories == 16 and ds.num_parts == 50
    assert ds.parts_of_category[0] == [0, 1, 2, 3] and ds.parts_of_category[4] == [12, 13, 14, 15]
    assert ds.parts_of_category[15] == [47, 48, 49]
    assert sum(len(p) for p in ds.parts_of_category) == 50
    flat = [p for parts in ds.parts_of_category for p in parts]
    assert flat == list(range(50))  # contiguous, in category order
    assert [len(ShapeNetPart(shapenet, s)) for s in ("train", "val", "test", "trainval")] == [3, 1, 2, 4]


def test_shapenetpart_items(shapenet):
    ds = ShapeNetPart(shapenet, "train", num_points=16)
    for i, expected_cat in enumerate([0, 4, 0]):  # a1 (Airplane), c1 (Chair), a2 (Airplane)
        item = ds[i]
        assert item["points"].shape == (16, 6) and item["points"].dtype == torch.float32
        assert item["seg"].shape == (16,) and item["seg"].dtype == torch.int64
        assert item["category"].dtype == torch.int64 and item["category"].shape == ()
        assert int(item["category"]) == expected_cat
        assert set(item["seg"].tolist()) <= set(ds.parts_of_category[expected_cat])
        assert item["points"][:, :3].norm(dim=1).max() <= 1.0 + 1e-5


def test_shapenetpart_eval_resampling_is_the_first_rows_cyclically(shapenet):
    ds = ShapeNetPart(shapenet, "test", num_points=25, normalize=False)
    pts, seg = _raw(shapenet, AIR, "a3")  # 10 rows < 25
    item = ds[0]
    rows = np.arange(25) % 10
    np.testing.assert_allclose(item["points"].numpy(), pts[rows], atol=1e-6)
    np.testing.assert_array_equal(item["seg"].numpy(), seg[rows])
    first = ShapeNetPart(shapenet, "test", num_points=8, normalize=False)[1]  # c3: 20 rows >= 8
    np.testing.assert_allclose(first["points"].numpy(), _raw(shapenet, CHAIR, "c3")[0][:8], atol=1e-6)


def test_shapenetpart_normalisation(shapenet):
    pts, seg = _raw(shapenet, AIR, "a3")
    item = ShapeNetPart(shapenet, "test", num_points=10)[0]  # all 10 rows, in file order
    np.testing.assert_allclose(item["points"].numpy(), normalize_unit_sphere(pts), atol=1e-5)
    xyz = item["points"][:, :3]
    assert xyz.norm(dim=1).max() == pytest.approx(1.0, abs=1e-5)
    assert xyz.mean(0).abs().max() < 1e-5
    np.testing.assert_allclose(item["points"][:, 3:].numpy(), pts[:, 3:], atol=1e-6)  # normals unchanged


def test_shapenetpart_train_resampling_deterministic(shapenet):
    a = ShapeNetPart(shapenet, "train", num_points=16, seed=3, normalize=False)
    b = ShapeNetPart(shapenet, "train", num_points=16, seed=3, normalize=False)
    c = ShapeNetPart(shapenet, "train", num_points=16, seed=4, normalize=False)
    assert torch.equal(a[0]["points"], b[0]["points"]) and torch.equal(a[0]["seg"], b[0]["seg"])
    assert torch.equal(a[0]["points"], a[0]["points"])  # the same index gives the same points
    assert not torch.equal(a[0]["points"], c[0]["points"])
    pts, seg = _raw(shapenet, AIR, "a1")  # 40 rows: a subset without replacement
    rows = [int(np.flatnonzero(np.abs(pts - p).max(1) < 1e-5)[0]) for p in a[0]["points"].numpy()]
    assert len(set(rows)) == 16
    np.testing.assert_array_equal(a[0]["seg"].numpy(), seg[rows])
    assert len(a[-1]["seg"]) == 16
    with pytest.raises(IndexError):
        a[3]


def test_shapenetpart_subset_category_file(shapenet):
    (shapenet / "synsetoffset2category.txt").write_text(f"Chair\t{CHAIR}\nAirplane\t{AIR}\n")
    ds = ShapeNetPart(shapenet, "train")
    assert ds.categories == ["Airplane", "Chair"] and ds.num_parts == 50
    assert ds.parts_of_category == [[0, 1, 2, 3], [12, 13, 14, 15]]
    assert [int(ds[i]["category"]) for i in range(3)] == [0, 1, 0]


def _raises(match_path, fn):
    with pytest.raises(ValueError, match=re.escape(str(match_path))) as info:
        fn()
    return str(info.value)


def test_shapenetpart_layout_errors(shapenet, tmp_path):
    msg = _raises(tmp_path / "nowhere", lambda: ShapeNetPart(tmp_path / "nowhere", "train"))
    assert "synsetoffset2category.txt" in msg  # states the expected layout
    with pytest.raises(ValueError, match="unknown split"):
        ShapeNetPart(shapenet, "training")

    split_dir = shapenet / "train_test_split"
    (split_dir / "shuffled_val_file_list.json").unlink()
    msg = _raises(split_dir / "shuffled_val_file_list.json", lambda: ShapeNetPart(shapenet, "val"))
    assert "missing" in msg
    ShapeNetPart(shapenet, "train")  # the other splits still work

    (split_dir / "shuffled_test_file_list.json").write_text('["shape_data/02691156/a3", ')
    msg = _raises(split_dir / "shuffled_test_file_list.json", lambda: ShapeNetPart(shapenet, "test"))
    assert "malformed JSON" in msg
    (split_dir / "shuffled_test_file_list.json").write_text('{"a": 1}')
    _raises(split_dir / "shuffled_test_file_list.json", lambda: ShapeNetPart(shapenet, "test"))
    (split_dir / "shuffled_test_file_list.json").write_text('["shape_data/99999999/x"]')
    _raises(split_dir / "shuffled_test_file_list.json", lambda: ShapeNetPart(shapenet, "test"))

    (shapenet / AIR / "a2.txt").unlink()
    msg = _raises(shapenet / AIR / "a2.txt", lambda: ShapeNetPart(shapenet, "train"))
    assert "missing" in msg

    (shapenet / "synsetoffset2category.txt").write_text("Teapot\t01234567\n")
    _raises(shapenet / "synsetoffset2category.txt", lambda: ShapeNetPart(shapenet, "train"))
    (shapenet / "synsetoffset2category.txt").unlink()
    _raises(shapenet / "synsetoffset2category.txt", lambda: ShapeNetPart(shapenet, "train"))


def test_shapenetpart_file_errors(shapenet):
    ds = ShapeNetPart(shapenet, "train", num_points=8)
    path = shapenet / AIR / "a1.txt"
    path.write_text("0 0 0 0 0 1 0\n0 0 1 0 0 1\n")  # second row: 6 columns
    msg = _raises(path, lambda: ds[0])
    assert "line 2" in msg and "expected 7 values, got 6" in msg and "x y z nx ny nz part" in msg

    path.write_text("0 0 0 0 0 1 0\n0 0 1 0 0 1 12\n")  # a Chair part id in an Airplane file
    msg = _raises(path, lambda: ds[0])
    assert "12" in msg and f"{PART_RANGES['Airplane'][0]}-{PART_RANGES['Airplane'][1]}" in msg
    path.write_text("0 0 0 0 0 1 0.5\n")
    _raises(path, lambda: ds[0])
    path.write_text("0 0 nan 0 0 1 0\n")
    _raises(path, lambda: ds[0])
    path.write_text("")
    _raises(path, lambda: ds[0])


# ----------------------------------------------------------------------- SyntheticParts


def test_synthetic_parts_attributes_and_sizes():
    ds = SyntheticParts()
    assert ds.categories == ["table", "lamp", "mushroom", "rocket"] and ds.num_categories == 4
    assert ds.parts_of_category == [[0, 1], [2, 3, 4], [5, 6], [7, 8, 9]] and ds.num_parts == 10
    assert ds.part_names[1] == ["base", "stem", "shade"]
    assert [len(SyntheticParts(s)) for s in ("train", "val", "test")] == [240, 48, 96]
    assert len(SyntheticParts("val", size=10)) == 10
    with pytest.raises(ValueError, match="split"):
        SyntheticParts("dev")
    with pytest.raises(IndexError):
        SyntheticParts("val", size=3)[3]


def test_synthetic_parts_items():
    ds = SyntheticParts("train", num_points=1024)
    for i in range(8):
        item = ds[i]
        pts, seg, cat = item["points"], item["seg"], int(item["category"])
        assert pts.shape == (1024, 6) and pts.dtype == torch.float32
        assert seg.shape == (1024,) and seg.dtype == torch.int64 and item["category"].dtype == torch.int64
        assert cat == i % 4
        assert set(seg.tolist()) == set(ds.parts_of_category[cat])  # every part is there, no other
        assert pts[:, :3].norm(dim=1).max() == pytest.approx(1.0, abs=1e-5)
        assert pts[:, :3].mean(0).abs().max() < 1e-5
        assert torch.allclose(pts[:, 3:].norm(dim=1), torch.ones(1024), atol=1e-5)


def test_synthetic_parts_determinism():
    a, b = make_part_sample(5, "train", 256, seed=1), make_part_sample(5, "train", 256, seed=1)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], make_part_sample(5, "test", 256, seed=1)[0])  # another split
    assert not np.array_equal(a[0], make_part_sample(5, "train", 256, seed=2)[0])  # another seed
    assert torch.equal(SyntheticParts("val", seed=1)[3]["points"], SyntheticParts("val", seed=1)[3]["points"])


@pytest.fixture
def noiseless(monkeypatch):
    monkeypatch.setattr(synthetic_parts, "NOISE_SIGMA", 0.0)


def test_synthetic_parts_normals_of_horizontal_disks(noiseless):
    # Table (category 0): the upper face of the top is horizontal, normal +z.
    pts, seg, _ = make_part_sample(0, "train", 2048)
    top = (seg == 0) & (pts[:, 2] > pts[seg == 0, 2].max() - 1e-4)
    assert top.sum() > 50
    np.testing.assert_allclose(pts[top, 3:], np.tile([0.0, 0.0, 1.0], (top.sum(), 1)), atol=1e-5)
    # Mushroom (category 2): the stem's bottom disk faces down.
    pts, seg, _ = make_part_sample(2, "train", 2048)
    stem = seg == 6
    bottom = stem & (pts[:, 2] < pts[stem, 2].min() + 1e-4)
    assert bottom.sum() > 5
    np.testing.assert_allclose(pts[bottom, 3:], np.tile([0.0, 0.0, -1.0], (bottom.sum(), 1)), atol=1e-5)


@pytest.mark.parametrize("index", range(4))
def test_synthetic_parts_normals_are_surface_normals(noiseless, index):
    # The normal is orthogonal to the local surface: compare it with the direction of least
    # spread of the nearest neighbours in the same part (edges and thin pieces blur some points).
    pts, seg, _ = make_part_sample(index, "train", 2048)
    xyz, nrm = pts[:, :3].astype(np.float64), pts[:, 3:].astype(np.float64)
    sq = (xyz**2).sum(1)
    d = sq[:, None] + sq[None] - 2 * xyz @ xyz.T + 1e3 * (seg[:, None] != seg[None])
    local = xyz[np.argsort(d, axis=1)[:, :8]]  # [N, 8, 3]
    least = np.linalg.svd(local - local.mean(1, keepdims=True))[2][:, -1]  # [N, 3]
    agreement = np.abs((least * nrm).sum(1))
    assert np.median(agreement) > 0.98


def test_synthetic_parts_outward_normals(noiseless):
    # Mushroom cap: the hemisphere's normals point away from the cap's centre (upwards overall).
    pts, seg, _ = make_part_sample(2, "train", 2048)
    cap = pts[seg == 5]
    assert (cap[:, 5] > -1e-6).mean() > 0.5
    # Rocket body (a closed tube + bottom disk): normals point away from the body's axis or down.
    pts, seg, _ = make_part_sample(3, "train", 2048)
    body = pts[seg == 7]
    side = np.abs(body[:, 5]) < 0.1
    axis_point = body[side, :3].mean(0)
    radial = body[side, :2] - axis_point[:2]
    assert ((radial * body[side, 3:5]).sum(1) > 0).mean() > 0.95


def test_synthetic_parts_generation_is_fast():
    make_part_sample(0, "train", 1024)
    times = []
    for i in range(20):
        start = time.perf_counter()
        make_part_sample(i, "train", 1024)
        times.append(time.perf_counter() - start)
    assert np.median(times) < 0.01
