"""Property-based bad input: truncated, corrupted and garbage files given to every reader either
load as finite float32 points or raise PointFileError naming the file -- nothing else."""

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from pointenet.data.io import PointFileError, read_points, write_pcd, write_ply  # noqa: E402

SUFFIXES = [".pcd", ".ply", ".off", ".npy", ".txt", ".xyz"]
FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _valid_bytes(suffix: str, tmp_path) -> bytes:
    pts = np.random.default_rng(0).random((40, 3)).astype(np.float32)
    path = tmp_path / f"valid{suffix}"
    if suffix == ".pcd":
        write_pcd(path, pts)
    elif suffix == ".ply":
        write_ply(path, pts)
    elif suffix == ".npy":
        np.save(path, pts)
    elif suffix == ".off":
        path.write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n")
    else:
        np.savetxt(path, pts)
    return path.read_bytes()


def _check(path):
    try:
        out = read_points(path, n_samples=64)
    except PointFileError as err:
        assert path.name in str(err)
        return
    assert out.dtype == np.float32 and out.ndim == 2 and out.shape[1] in (3, 6)
    assert len(out) > 0 and np.isfinite(out).all()


@pytest.mark.parametrize("suffix", SUFFIXES)
@FUZZ
@given(data=st.data())
def test_truncated_and_corrupted_files(tmp_path, suffix, data):
    raw = bytearray(_valid_bytes(suffix, tmp_path))
    cut = data.draw(st.integers(0, len(raw)))
    raw = raw[:cut]
    for _ in range(data.draw(st.integers(0, 4))):
        if raw:
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(bytes(raw))
    _check(path)


@pytest.mark.parametrize("suffix", SUFFIXES)
@FUZZ
@given(blob=st.binary(max_size=2048))
def test_garbage_files(tmp_path, suffix, blob):
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(blob)
    _check(path)


def _valid_h5(tmp_path) -> bytes:
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "valid.h5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        f["data"] = rng.random((4, 32, 3)).astype(np.float32)
        f["label"] = rng.integers(0, 3, (4, 1)).astype(np.uint8)
    return path.read_bytes()


@FUZZ
@given(data=st.data())
def test_truncated_and_corrupted_h5(tmp_path, data):
    """The HDF5 reader (ModelNet40 h5, ScanObjectNN) on truncated / bit-flipped files."""
    from pointenet.data.modelnet import read_h5_arrays

    raw = bytearray(_valid_h5(tmp_path))
    raw = raw[:data.draw(st.integers(0, len(raw)))]
    for _ in range(data.draw(st.integers(0, 6))):
        if raw:
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    path = tmp_path / "fuzzed.h5"
    path.write_bytes(bytes(raw))
    try:
        points, labels = read_h5_arrays(path)
    except PointFileError as err:
        assert path.name in str(err)
        return
    assert points.dtype == np.float32 and points.ndim == 3 and points.shape[2] == 3
    assert np.isfinite(points).all() and labels.dtype == np.int64 and len(labels) == len(points)


@pytest.mark.parametrize("layout", ["data-is-group", "string-label", "scalar-data", "2d-data",
                                    "label-too-short", "nan", "float-label", "no-label"])
def test_adversarial_h5_layouts(tmp_path, layout):
    h5py = pytest.importorskip("h5py")
    from pointenet.data.modelnet import read_h5_arrays

    path = tmp_path / f"{layout}.h5"
    pts = np.zeros((3, 8, 3), np.float32)
    with h5py.File(path, "w") as f:
        data = {"scalar-data": np.float32(1), "2d-data": pts[0], "nan": np.full_like(pts, np.nan)}.get(layout, pts)
        if layout == "data-is-group":
            f.create_group("data")
        else:
            f["data"] = data
        label = {"string-label": np.array([b"a", b"b", b"c"]), "label-too-short": np.zeros(2, np.int64),
                 "float-label": np.zeros(3, np.float32)}.get(layout, np.zeros(3, np.int64))
        if layout != "no-label":
            f["label"] = label
    with pytest.raises(PointFileError, match=path.name):
        read_h5_arrays(path)
