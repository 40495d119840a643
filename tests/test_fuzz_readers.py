"""Property-based tests of the point file readers.

* Round trips: random clouds written in every format and encoding by writers in this file
  (independent of :mod:`pointenet.data.io`) read back bit for bit.
* Bad input: truncated, corrupted, extended and garbage files either load as finite float32
  points or raise PointFileError naming the file -- nothing else; binary files with data cut
  short or going on past the declared size always raise."""

import struct

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from pointenet.data.io import PointFileError, read_points, write_pcd, write_ply  # noqa: E402

SUFFIXES = [".pcd", ".ply", ".off", ".npy", ".txt", ".xyz"]
FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


# ----------------------------------------------------------------------------- writers of the tests


def random_cloud(seed: int, normals: bool) -> np.ndarray:
    """float32 ``[N, 3 or 6]``: magnitudes from 1e-30 to 1e30, -0.0, subnormals, repeated rows and runs."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 80))
    c = 6 if normals else 3
    pts = rng.normal(size=(n, c)) * 10.0 ** rng.integers(-30, 31, size=(n, c))
    specials = np.array([-0.0, 1e-40, -3e-45, 3.4e38, -1.0, 0.0, 2**-149, 0.1], dtype=np.float32)
    mask = rng.random((n, c)) < 0.15
    pts[mask] = rng.choice(specials, size=int(mask.sum()))
    pts = pts.astype(np.float32)
    if n > 4:
        pts[n // 2 :] = pts[: n - n // 2]  # repeated rows: LZF back-references
    if n > 12:  # runs of equal values: overlapping LZF back-references (0x41414141: 4 equal non-zero bytes)
        pts[1:4], pts[5:9], pts[9:12] = np.uint32(0x41414141).view(np.float32), pts[4], 0.0
    return pts


def text_value(v: np.float32) -> str:
    """Shortest text that reads back as the same float64, hence as the same float32."""
    return repr(float(v))


def text_rows(rows: np.ndarray, sep: str = " ") -> str:
    return "".join(sep.join(text_value(v) for v in row) + "\n" for row in rows)


def lzf_compress(data: bytes) -> bytes:
    """Greedy LZF: 3-byte matches found through a table of last positions, literal runs of <= 32."""
    out, lit, last, i = bytearray(), bytearray(), {}, 0

    def flush():
        for k in range(0, len(lit), 32):
            out.extend(bytes([len(lit[k : k + 32]) - 1]) + lit[k : k + 32])
        lit.clear()

    while i < len(data):
        key = data[i : i + 3]
        ref = last.get(key) if len(key) == 3 else None
        if len(key) == 3:
            last[key] = i
        if ref is None or i - ref - 1 >= 8192:
            lit.append(data[i])
            i += 1
            continue
        length = 3
        while i + length < len(data) and length < 264 and data[ref + length] == data[i + length]:
            length += 1
        flush()
        off, code = i - ref - 1, length - 2
        if code < 7:
            out.extend(bytes([(code << 5) | (off >> 8), off & 0xFF]))
        else:
            out.extend(bytes([(7 << 5) | (off >> 8), code - 7, off & 0xFF]))
        i += length
    flush()
    return bytes(out)


def pcd_file(pts: np.ndarray, data: str, seed: int) -> bytes:
    """PCD v0.7 with an extra uint16 ``intensity`` field at a random place and x stored as F8."""
    names = ["x", "y", "z"] + (["normal_x", "normal_y", "normal_z"] if pts.shape[1] == 6 else [])
    types = ["<f8"] + ["<f4"] * (len(names) - 1)
    at = int(np.random.default_rng(seed).integers(0, len(names) + 1))
    names.insert(at, "intensity")
    types.insert(at, "<u2")
    cols = list(pts.T)
    cols.insert(at, np.arange(len(pts)) % 65536)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(names)}\n"
            f"SIZE {' '.join(str(np.dtype(t).itemsize) for t in types)}\n"
            f"TYPE {' '.join('U' if t == '<u2' else 'F' for t in types)}\nCOUNT {' '.join(['1'] * len(names))}\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA {data}\n").encode()
    if data == "ascii":
        rows = ["".join(" ".join(str(int(v)) if t == "<u2" else text_value(v) for v, t in zip(row, types)))
                for row in zip(*cols)]
        return head + ("\n".join(rows) + "\n").encode()
    if data == "binary":
        rec = np.zeros(len(pts), dtype=[(f"f{i}", t) for i, t in enumerate(types)])
        for i, col in enumerate(cols):
            rec[f"f{i}"] = col
        return head + rec.tobytes()
    raw = b"".join(np.asarray(col, dtype=t).tobytes() for col, t in zip(cols, types))
    stream = lzf_compress(raw)
    return head + struct.pack("<II", len(stream), len(raw)) + stream


def ply_file(pts: np.ndarray, fmt: str) -> bytes:
    """PLY: vertex x y z [nx ny nz] + uchar red green blue, then a face element of triangles."""
    n = len(pts)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if pts.shape[1] == 6 else [])
    faces = np.arange(3 * (n // 3)).reshape(-1, 3)
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {n}\n" + "".join(f"property float {a}\n" for a in names)
            + "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            + f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    colours = (np.arange(3 * n).reshape(n, 3) * 37) % 256
    if fmt == "ascii":
        rows = "".join(" ".join([text_value(v) for v in p] + [str(c) for c in rgb]) + "\n"
                       for p, rgb in zip(pts, colours))
        return head + (rows + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)).encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    body = b"".join(struct.pack(f"{e}{len(names)}f3B", *p, *rgb) for p, rgb in zip(pts, colours))
    return head + body + b"".join(struct.pack(f"{e}B3i", 3, *f) for f in faces)


def npy_file(pts: np.ndarray, dtype: str) -> bytes:
    """NPY format 1.0 written by hand: magic, header dict padded to 64 bytes, raw C-order data."""
    descr = {"<f4": "<f4", ">f4": ">f4", "<f8": "<f8"}[dtype]
    header = "{" + f"'descr': '{descr}', 'fortran_order': False, 'shape': {tuple(pts.shape)}, " + "}"
    pad = 64 - (10 + len(header) + 1) % 64
    header = (header + " " * pad + "\n").encode("latin1")
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + pts.astype(dtype).tobytes()


def off_file(pts: np.ndarray) -> bytes:
    faces = "".join(f"3 {i} {i + 1} {i + 2}\n" for i in range(0, len(pts) - 2, 3))
    head = "NOFF" if pts.shape[1] == 6 else "OFF"
    return f"{head}\n{len(pts)} {faces.count(chr(10))} 0\n{text_rows(pts)}{faces}".encode()


ENCODINGS = ["pcd-ascii", "pcd-binary", "pcd-binary_compressed", "ply-ascii", "ply-binary_little_endian",
             "ply-binary_big_endian", "npy-<f4", "npy->f4", "npy-<f8", "txt", "xyz", "pts", "csv", "csv-names",
             "off"]


def encode(pts: np.ndarray, encoding: str, seed: int) -> tuple[str, bytes]:
    """(suffix, file bytes) of ``pts`` in ``encoding``."""
    kind, _, variant = encoding.partition("-")
    if kind == "pcd":
        return ".pcd", pcd_file(pts, variant, seed)
    if kind == "ply":
        return ".ply", ply_file(pts, variant)
    if kind == "npy":
        return ".npy", npy_file(pts, variant)
    if kind == "off":
        return ".off", off_file(pts)
    sep = "," if kind == "csv" else " "
    head = f"{len(pts)}\n" if kind == "pts" else ""
    if variant == "names":
        head = ",".join(["x", "y", "z", "nx", "ny", "nz"][: pts.shape[1]]) + "\n"
    return f".{kind}", (head + text_rows(pts, sep)).encode()


def read_back(path, encoding: str, normals: bool) -> np.ndarray:
    """``read_points``, naming the normal columns of headerless files (the others name their own)."""
    headerless = encoding.split("-")[0] in ("npy", "txt", "xyz", "pts", "csv") and encoding != "csv-names"
    return read_points(path, **({"columns": "xyz+normals"} if normals and headerless else {}))


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("normals", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_is_exact(tmp_path, encoding, normals, seed):
    pts = random_cloud(seed + 10 * normals, normals)
    suffix, data = encode(pts, encoding, seed)
    path = tmp_path / f"cloud{suffix}"
    path.write_bytes(data)
    out = read_back(path, encoding, normals)
    assert out.dtype == np.float32 and out.shape == pts.shape
    np.testing.assert_array_equal(out.view(np.uint32), pts.view(np.uint32))  # bit for bit, -0.0 included


def test_lzf_compressor_of_the_tests_uses_back_references():
    raw = pcd_file(random_cloud(0, True), "binary", 0)
    assert len(lzf_compress(raw * 3)) < 1.5 * len(raw)


def test_npy_writer_of_the_tests_matches_numpy(tmp_path):
    for dtype in ("<f4", ">f4", "<f8"):
        pts = random_cloud(3, True)
        np.save(tmp_path / "ref.npy", pts.astype(dtype))
        assert npy_file(pts, dtype) == (tmp_path / "ref.npy").read_bytes()


BINARY = ["pcd-binary", "pcd-binary_compressed", "ply-binary_little_endian", "ply-binary_big_endian", "npy-<f4"]
HEADERED = BINARY + ["pcd-ascii", "ply-ascii", "off"]


@pytest.mark.parametrize("encoding", HEADERED)
@FUZZ
@given(data=st.data())
def test_data_past_the_declared_size(tmp_path, encoding, data):
    """A valid file with bytes appended: binary formats always raise; others raise or read the same."""
    pts = random_cloud(data.draw(st.integers(0, 3)), data.draw(st.booleans()))
    suffix, valid = encode(pts, encoding, 0)
    extra = data.draw(st.binary(min_size=1, max_size=64).filter(lambda b: b not in (b"\n", b"\r\n")))
    path = tmp_path / f"longer{suffix}"
    path.write_bytes(valid + extra)
    try:
        out = read_back(path, encoding, pts.shape[1] == 6)
    except PointFileError as err:
        assert path.name in str(err)
        return
    assert encoding not in BINARY, "binary data past the declared size were read"
    np.testing.assert_array_equal(out.view(np.uint32), pts.view(np.uint32))


@pytest.mark.parametrize("encoding", BINARY)
@FUZZ
@given(data=st.data())
def test_binary_data_cut_short(tmp_path, encoding, data):
    pts = random_cloud(data.draw(st.integers(0, 3)), data.draw(st.booleans()))
    suffix, valid = encode(pts, encoding, 0)
    path = tmp_path / f"short{suffix}"
    path.write_bytes(valid[: data.draw(st.integers(0, len(valid) - 1))])
    with pytest.raises(PointFileError, match=path.name):
        read_points(path)


# ----------------------------------------------------------------------------- bad input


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
