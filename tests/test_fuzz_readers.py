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
