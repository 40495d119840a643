"""Tests for the procedurally generated default data set (pointenet.data.synthetic)."""

import numpy as np
import pytest
import torch

from pointenet.data import synthetic as syn
from pointenet.data.synthetic import SHAPE_CLASSES, SyntheticShapes, make_sample, sample_shape

N_CLASSES = len(SHAPE_CLASSES)


def _rng(seed=0):
    return np.random.default_rng(seed)


# ------------------------------------------------------------------------ class list


def test_class_list():
    assert len(SHAPE_CLASSES) >= 10
    assert len(set(SHAPE_CLASSES)) == len(SHAPE_CLASSES)
    assert all(isinstance(c, str) for c in SHAPE_CLASSES)


@pytest.mark.parametrize("name", SHAPE_CLASSES)
def test_sample_shape_basic(name):
    pts = sample_shape(name, 777, _rng(1))
    assert pts.shape == (777, 3) and pts.dtype == np.float32
    assert np.isfinite(pts).all()
    norms = np.linalg.norm(pts, axis=1)
    assert 0.3 < norms.max() <= 1.3  # roughly unit sized
    # Deterministic given the generator state.
    np.testing.assert_array_equal(pts, sample_shape(name, 777, _rng(1)))


def test_sample_shape_errors():
    with pytest.raises(ValueError, match="unknown shape"):
        sample_shape("teapot", 10, _rng())
    with pytest.raises(ValueError, match="n_points"):
        sample_shape("sphere", 0, _rng())


# ---------------------------------------------------------------- geometric oracles


def test_sphere_oracle():
    pts = sample_shape("sphere", 4000, _rng()).astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), syn.SPHERE_RADIUS, atol=1e-6)
    # Uniform on the sphere: mean near 0, each coordinate uniform in [-r, r] (Archimedes).
    assert np.abs(pts.mean(axis=0)).max() < 0.05
    assert abs(np.mean(pts[:, 2] > 0.5 * syn.SPHERE_RADIUS) - 0.25) < 0.03


def test_cube_oracle():
    h = syn.CUBE_HALF
    pts = sample_shape("cube", 6000, _rng()).astype(np.float64)
    np.testing.assert_allclose(np.abs(pts).max(axis=1), h, atol=1e-6)
    # Each of the six faces gets about 1/6 of the points.
    axis = np.argmax(np.abs(pts), axis=1)
    face = axis * 2 + (pts[np.arange(len(pts)), axis] > 0)
    counts = np.bincount(face, minlength=6) / len(pts)
    np.testing.assert_allclose(counts, 1 / 6, atol=0.03)


def test_cylinder_oracle_and_area_weighting():
    r, h = syn.CYLINDER_RADIUS, syn.CYLINDER_HALF_HEIGHT
    pts = sample_shape("cylinder", 20000, _rng()).astype(np.float64)
    radial = np.hypot(pts[:, 0], pts[:, 1])
    on_cap = np.isclose(np.abs(pts[:, 2]), h, atol=1e-6) & (radial <= r + 1e-6)
    on_side = np.isclose(radial, r, atol=1e-6) & (np.abs(pts[:, 2]) <= h + 1e-6)
    assert (on_cap | on_side).all()
    cap_fraction = np.mean(on_cap & ~on_side)
    expected = (2 * np.pi * r**2) / (2 * np.pi * r**2 + 2 * np.pi * r * 2 * h)
    assert abs(cap_fraction - expected) < 0.03
    # Uniform on the caps: radial CDF is (rho / r)^2.
    cap_r = radial[on_cap & ~on_side]
    assert abs(np.mean(cap_r < r / np.sqrt(2)) - 0.5) < 0.05


def test_torus_oracle():
    big, small = syn.TORUS_MAJOR, syn.TORUS_MINOR
    pts = sample_shape("torus", 5000, _rng()).astype(np.float64)
    implicit = (np.hypot(pts[:, 0], pts[:, 1]) - big) ** 2 + pts[:, 2] ** 2 - small**2
    np.testing.assert_allclose(implicit, 0.0, atol=1e-5)
    # Area weighting: the outer half (rho > R) has area fraction (1/2 + 1/pi * r/R).
    outer = np.mean(np.hypot(pts[:, 0], pts[:, 1]) > big)
    assert abs(outer - (0.5 + small / (np.pi * big))) < 0.03


def test_occlusion_helper():
    rng = _rng(3)
    pts = sample_shape("sphere", 1000, rng).astype(np.float64)
    out = syn._occlude(pts, rng)
    assert out.shape == pts.shape
    # Every output row is an input row, and at most ~25% of the input is missing.
    kept = np.unique(out, axis=0)
    assert 0.74 * len(pts) <= len(kept) <= 0.96 * len(pts)
    assert np.isin(out.view([("", out.dtype)] * 3), pts.view([("", pts.dtype)] * 3)).all()


# ------------------------------------------------------------------------ make_sample


def test_make_sample_shapes_and_normalisation():
    for i in range(2 * N_CLASSES):
        pts, label = make_sample(i, "train", n_points=512, seed=0)
        assert pts.shape == (512, 3) and pts.dtype == np.float32
        assert isinstance(label, int) and label == i % N_CLASSES
        assert np.isfinite(pts).all()
        assert abs(np.linalg.norm(pts, axis=1).max() - 1.0) < 1e-5
        assert np.abs(pts.mean(axis=0)).max() < 1e-5


def test_make_sample_determinism():
    a, la = make_sample(5, "train", seed=3)
    b, lb = make_sample(5, "train", seed=3)
    np.testing.assert_array_equal(a, b)
    assert la == lb
    others = [make_sample(5, "train", seed=4), make_sample(5, "val", seed=3),
              make_sample(5, "test", seed=3), make_sample(5 + N_CLASSES, "train", seed=3)]
    for other, label in others:
        assert label == la and not np.allclose(a, other)


def test_make_sample_errors():
    with pytest.raises(ValueError, match="split"):
        make_sample(0, "validation")
    with pytest.raises(ValueError, match="n_points"):
        make_sample(0, "train", n_points=0)
    with pytest.raises(ValueError):
        make_sample(-1, "train")


def test_make_sample_single_point():
    pts, _ = make_sample(0, "train", n_points=1)
    assert pts.shape == (1, 3) and np.isfinite(pts).all()


# ------------------------------------------------------------------------ dataset


def test_dataset_defaults_and_items():
    for split, per_class in (("train", 100), ("val", 20), ("test", 40)):
        ds = SyntheticShapes(split)
        assert len(ds) == per_class * N_CLASSES
        assert ds.classes == list(SHAPE_CLASSES) and ds.num_classes == N_CLASSES
    ds = SyntheticShapes("val", size=2 * N_CLASSES, n_points=256, seed=1)
    item = ds[3]
    assert set(item) == {"points", "label"}
    assert item["points"].dtype == torch.float32 and item["points"].shape == (256, 3)
    assert item["label"].dtype == torch.long and item["label"].ndim == 0
    assert item["label"].item() == 3
    np.testing.assert_array_equal(item["points"].numpy(), make_sample(3, "val", 256, 1)[0])
    labels = np.array([ds[i]["label"].item() for i in range(len(ds))])
    np.testing.assert_array_equal(np.bincount(labels, minlength=N_CLASSES), 2)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["points"].shape == (4, 256, 3) and batch["label"].shape == (4,)


def test_dataset_class_subset():
    ds = SyntheticShapes("train", size=6, n_points=64, classes=("torus", "cube"))
    assert ds.classes == ["torus", "cube"] and ds.num_classes == 2
    assert [ds[i]["label"].item() for i in range(6)] == [0, 1, 0, 1, 0, 1]


def test_dataset_errors():
    ds = SyntheticShapes("test", size=5, n_points=16)
    with pytest.raises(IndexError):
        ds[5]
    with pytest.raises(IndexError):
        ds[-6]
    with pytest.raises(ValueError, match="split"):
        SyntheticShapes("dev")
    with pytest.raises(ValueError, match="n_points"):
        SyntheticShapes("train", n_points=0)
    with pytest.raises(ValueError, match="unknown shape"):
        SyntheticShapes("train", classes=("sphere", "teapot"))


# ------------------------------------------------------------------------ learnability


def _descriptor(pts, bins=16):
    d = np.linalg.norm(pts - pts.mean(axis=0), axis=1)
    hist, _ = np.histogram(d, bins=bins, range=(0.0, 1.0))
    return hist / len(pts)


def test_classes_are_separable_by_nearest_centroid():
    def features(split, per_class):
        data = [make_sample(i, split, n_points=512, seed=0) for i in range(per_class * N_CLASSES)]
        return np.stack([_descriptor(p) for p, _ in data]), np.array([y for _, y in data])

    x_train, y_train = features("train", 30)
    x_test, y_test = features("test", 10)
    centroids = np.stack([x_train[y_train == c].mean(axis=0) for c in range(N_CLASSES)])
    dist = ((x_test[:, None, :] - centroids[None]) ** 2).sum(-1)
    accuracy = np.mean(dist.argmin(axis=1) == y_test)
    assert accuracy > 2.5 / N_CLASSES, accuracy
