"""Tests of pointenet.data.io: hand-made fixture files in the official formats, exact round-trips."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest

from pointenet.data import io as pio
from pointenet.data.io import (
    SUPPORTED_SUFFIXES,
    PointFileError,
    read_npy,
    read_off,
    read_pcd,
    read_ply,
    read_points,
    read_txt,
    write_pcd,
    write_ply,
)

MODELNET10 = Path(__file__).resolve().parents[2] / "shared" / "data" / "modelnet10"

XYZ = np.array([[0, 1, 2], [-1.5, 0.25, 3], [1e-3, -2e5, 7.125], [4, 5, -6.5]], dtype=np.float32)
NRM = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.6, 0.8, 0.0]], dtype=np.float32)


def pcd_header(fields, sizes, types, counts, n, data, version="0.7"):
    return (
        f"# .PCD v{version} - Point Cloud Data file format\nVERSION {version}\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\nDATA {data}\n"
    ).encode("ascii")


def lzf_literal(data: bytes) -> bytes:
    """LZF stream made only of literal runs (control byte = run length - 1, runs of <= 32 bytes)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def compressed_body(stream: bytes, usize: int) -> bytes:
    return struct.pack("<II", len(stream), usize) + stream


def write(path: Path, content) -> Path:
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


# ----------------------------------------------------------------------------- PCD


def test_pcd_ascii_with_extra_fields(tmp_path):
    rows = []
    for i, (p, n) in enumerate(zip(XYZ, NRM)):
        rows.append(" ".join(f"{v:.9g}" for v in [*p, 4.2108e06, i, i + 0.5, *n, 17]))
    head = pcd_header(
        ["x", "y", "z", "rgb", "hist", "normal_x", "normal_y", "normal_z", "label"],
        [4, 4, 4, 4, 4, 4, 4, 4, 2], list("FFFFFFFFU"), [1, 1, 1, 1, 2, 1, 1, 1, 1], 4, "ascii",
    )  # fmt: skip
    path = write(tmp_path / "a.pcd", head + ("\n".join(rows) + "\n").encode())
    out = read_pcd(path)
    assert out.dtype == np.float32 and out.shape == (4, 6)
    np.testing.assert_array_equal(out, np.concatenate([XYZ, NRM], axis=1))


def test_pcd_binary_mixed_types_and_counts(tmp_path):
    n = len(XYZ)
    dtype = [("i", "u1"), ("x", "<f8"), ("y", "<f4"), ("z", "<f4"), ("lab", "<i2"), ("hist", "<f4", (3,)),
             ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"), ("big", "<u8")]  # fmt: skip
    rec = np.zeros(n, dtype=dtype)
    rec["i"], rec["x"], rec["y"], rec["z"] = 200, XYZ[:, 0], XYZ[:, 1], XYZ[:, 2]
    rec["lab"], rec["hist"], rec["big"] = -7, 9.5, 2**40
    rec["nx"], rec["ny"], rec["nz"] = NRM.T
    names = ["intensity", "x", "y", "z", "label", "hist", "nx", "ny", "nz", "big"]
    sizes, counts = [1, 8, 4, 4, 2, 4, 4, 4, 4, 8], [1, 1, 1, 1, 1, 3, 1, 1, 1, 1]
    head = pcd_header(names, sizes, list("UFFFIFFFFU"), counts, n, "binary")
    out = read_pcd(write(tmp_path / "b.pcd", head + rec.tobytes()))
    np.testing.assert_array_equal(out, np.concatenate([XYZ, NRM], axis=1))


def test_pcd_binary_xyz_only_hand_packed(tmp_path):
    body = b"".join(struct.pack("<fff", *p) for p in XYZ)
    head = pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 4, "binary")
    out = read_pcd(write(tmp_path / "c.pcd", head + body))
    assert out.shape == (4, 3)
    np.testing.assert_array_equal(out, XYZ)


def test_pcd_binary_compressed_literal_only(tmp_path):
    inten = np.arange(4, dtype="<u2") * 1000
    columns = XYZ[:, 0].tobytes() + XYZ[:, 1].tobytes() + XYZ[:, 2].tobytes() + inten.tobytes()
    head = pcd_header(["x", "y", "z", "intensity"], [4, 4, 4, 2], "FFFU", [1] * 4, 4, "binary_compressed")
    path = write(tmp_path / "lit.pcd", head + compressed_body(lzf_literal(columns), len(columns)))
    np.testing.assert_array_equal(read_pcd(path), XYZ)


def test_pcd_binary_compressed_back_references(tmp_path):
    one, a, b = struct.pack("<f", 1.0), struct.pack("<ff", 2.0, -1.5), struct.pack("<ff", 3.0, 4.0)
    stream = (
        bytes([3]) + one + bytes([0xE0, 28 - 2 - 7, 4 - 1])  # x: 1.0, long back-ref 28 bytes, distance 4
        + bytes([7]) + a + bytes([0xE0, 24 - 2 - 7, 8 - 1])  # y: (2, -1.5), long back-ref 24, distance 8
        + bytes([7]) + b + bytes([(8 - 2) << 5, 8 - 1])  # z: (3, 4), short back-ref 8 bytes, distance 8
        + lzf_literal(struct.pack("<4f", 5, 6, 7, 8))
    )  # fmt: skip
    head = pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 8, "binary_compressed")
    out = read_pcd(write(tmp_path / "ref.pcd", head + compressed_body(stream, 96)))
    expected = np.stack([np.ones(8), np.tile([2.0, -1.5], 4), [3, 4, 3, 4, 5, 6, 7, 8]], axis=1)
    np.testing.assert_array_equal(out, expected.astype(np.float32))


def test_lzf_decompress_known_answers():
    assert pio._lzf_decompress(b"\x02abc" + bytes([(7 - 2) << 5, 2]), 10) == b"abcabcabca"
    # 300 random bytes, then a back-ref to distance 300 (uses the offset's high bits)
    lit = np.random.default_rng(1).integers(0, 256, 300, dtype=np.uint8).tobytes()
    stream = lzf_literal(lit) + bytes([(3 << 5) | (299 >> 8), 299 & 0xFF])
    assert pio._lzf_decompress(stream, 305) == lit + lit[:5]
    with pytest.raises(ValueError, match="before the start"):
        pio._lzf_decompress(b"\x00a" + bytes([0x20, 5]), 4)
    with pytest.raises(ValueError, match="expected 5"):
        pio._lzf_decompress(b"\x02abc", 5)


def test_pcd_corrupt_lzf(tmp_path):
    stream = bytes([0xE0, 0, 0]) + bytes(40)  # back-reference with nothing decoded yet
    head = pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 1, "binary_compressed")
    path = write(tmp_path / "bad_lzf.pcd", head + compressed_body(stream, 12))
    with pytest.raises(PointFileError, match="bad_lzf.pcd: corrupt LZF"):
        read_pcd(path)


def test_pcd_header_errors(tmp_path):
    no_z = write(tmp_path / "noz.pcd", pcd_header("xy", [4, 4], "FF", [1, 1], 1, "ascii") + b"1 2\n")
    with pytest.raises(PointFileError, match="noz.pcd: no z field"):
        read_pcd(no_z)
    bad = write(tmp_path / "bad.pcd", pcd_header("xyz", [4, 4], "FFF", [1] * 3, 1, "ascii") + b"1 2 3\n")
    with pytest.raises(PointFileError, match="bad.pcd: malformed PCD header"):
        read_pcd(bad)
    ply = write(tmp_path / "ply.pcd", "ply\nformat ascii 1.0\n")
    with pytest.raises(PointFileError, match="ply.pcd: malformed PCD header"):
        read_pcd(ply)


# ----------------------------------------------------------------------------- PLY

FACES = [(0, 1, 2), (0, 2, 3)]


def ply_header(fmt, vertex_props, before="", after=""):
    props = "".join(f"property {t} {n}\n" for t, n in vertex_props)
    return (f"ply\nformat {fmt} 1.0\ncomment hand made\n{before}element vertex 4\n{props}"
            f"{after}end_header\n").encode()  # fmt: skip


def test_ply_ascii_with_faces(tmp_path):
    props = [("float", n) for n in "xyz"] + [("uchar", "red")] + [("float", n) for n in ("nx", "ny", "nz")]
    face = "element face 2\nproperty list uchar int vertex_indices\n"
    rows = "".join(" ".join(f"{v:.9g}" for v in [*p, 255, *n]) + "\n" for p, n in zip(XYZ, NRM))
    faces = "".join(f"3 {a} {b} {c}\n" for a, b, c in FACES)
    data = ply_header("ascii", props, after=face) + (rows + faces).encode()
    out = read_ply(write(tmp_path / "a.ply", data))
    np.testing.assert_array_equal(out, np.concatenate([XYZ, NRM], axis=1))


@pytest.mark.parametrize("fmt,endian", [("binary_little_endian", "<"), ("binary_big_endian", ">")])
def test_ply_binary_with_list_elements_before_and_after(tmp_path, fmt, endian):
    before = "element material 2\nproperty list uchar float params\nproperty int id\n"
    after = "element face 2\nproperty list uchar int vertex_indices\nproperty uchar flags\n"
    props = [("double", "x"), ("float32", "y"), ("float64", "z"), ("short", "s")]
    props += [("float", n) for n in ("nx", "ny", "nz")]
    mats = struct.pack(endian + "B2fi", 2, 0.5, 1.5, 7) + struct.pack(endian + "Bi", 0, 8)
    codes = [("x", "f8"), ("y", "f4"), ("z", "f8"), ("s", "i2"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    vert = np.zeros(4, dtype=[(name, endian + code) for name, code in codes])
    vert["x"], vert["y"], vert["z"], vert["s"] = XYZ[:, 0], XYZ[:, 1], XYZ[:, 2], -3
    vert["nx"], vert["ny"], vert["nz"] = NRM.T
    faces = b"".join(struct.pack(endian + "B3iB", 3, *f, 1) for f in FACES)
    data = ply_header(fmt, props, before, after) + mats + vert.tobytes() + faces
    out = read_ply(write(tmp_path / f"{fmt}.ply", data))
    np.testing.assert_array_equal(out, np.concatenate([XYZ, NRM], axis=1))


ALL_TYPES = "char uchar short ushort int uint int8 uint8 int16 uint16 int32 uint32".split()


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_all_property_types_and_vertex_list(tmp_path, fmt):
    props = [(t, f"p{i}") for i, t in enumerate(ALL_TYPES)]
    props += [("float", "x"), ("list uchar int", "idx"), ("double", "y"), ("float32", "z")]
    codes = "bBhHiIbBhHiI"
    if fmt == "ascii":
        rows = (" ".join(["1"] * 12) + f" {p[0]:.9g} 2 5 6 {p[1]:.9g} {p[2]:.9g}\n" for p in XYZ)
        body = "".join(rows).encode()
    else:
        fmt_ = "<" + codes + "fB2idf"
        body = b"".join(struct.pack(fmt_, *[1] * 12, p[0], 2, 5, 6, p[1], p[2]) for p in XYZ)
    out = read_ply(write(tmp_path / "types.ply", ply_header(fmt, props) + body))
    np.testing.assert_array_equal(out, XYZ)


def test_ply_errors(tmp_path):
    props = [("float", "x"), ("float", "y"), ("float", "z")]
    short = write(tmp_path / "short.ply", ply_header("binary_little_endian", props) + bytes(20))
    msg = "short.ply: truncated binary data: element 'vertex' needs 48 bytes, got 20"
    with pytest.raises(PointFileError, match=msg):
        read_ply(short)
    bad = write(tmp_path / "bad.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\n")
    with pytest.raises(PointFileError, match="bad.ply: malformed PLY header"):
        read_ply(bad)
    noend = write(tmp_path / "noend.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n")
    with pytest.raises(PointFileError, match="noend.ply: malformed PLY header: no end_header"):
        read_ply(noend)


# ----------------------------------------------------------------------------- OFF

CUBE_V = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
CUBE_F = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def off_text(verts, faces, header="OFF\n"):
    body = "".join(" ".join(map(str, v)) + "\n" for v in verts)
    body += "".join(f"{len(f)} {' '.join(map(str, f))}\n" for f in faces)
    counts = f"{len(verts)} {len(faces)} 0\n"
    return header + counts + body


def test_off_cube_samples_lie_on_surface(tmp_path):
    path = write(tmp_path / "cube.off", "# a comment\n" + off_text(CUBE_V, CUBE_F))
    pts = read_off(path, n_samples=2000, seed=3)
    assert pts.shape == (2000, 3) and pts.dtype == np.float32
    np.testing.assert_allclose(np.abs(pts).max(axis=1), 0.5, atol=1e-6)
    assert np.abs(pts).max() <= 0.5 + 1e-6
    assert len(np.unique(np.argmax(np.abs(pts), axis=1))) == 3  # all three face orientations are hit


def test_off_area_weighting_and_seed(tmp_path):
    verts = [(0, 0, 0), (3, 0, 0), (0, 1, 0), (0, 0, 5), (1, 0, 5), (0, 1, 5)]  # areas 1.5 and 0.5
    path = write(tmp_path / "two.off", off_text(verts, [(0, 1, 2), (3, 4, 5)]))
    pts = read_points(path, n_samples=4000, seed=0)
    assert set(np.unique(pts[:, 2])) == {0.0, 5.0}
    assert 2700 < int(np.sum(pts[:, 2] == 0)) < 3300  # expected 3000, std ~27
    np.testing.assert_array_equal(pts, read_points(path, n_samples=4000, seed=0))
    assert not np.array_equal(pts, read_points(path, n_samples=4000, seed=1))


def test_off_samples_uniform_inside_triangle(tmp_path):
    path = write(tmp_path / "tri.off", off_text([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)]))
    pts = read_off(path, n_samples=4000, seed=0)
    assert (pts[:, :2] >= 0).all() and (pts[:, 0] + pts[:, 1] <= 1 + 1e-6).all()
    np.testing.assert_allclose(pts.mean(axis=0), [1 / 3, 1 / 3, 0], atol=0.02)  # centroid; std ~0.004


def test_off_vertices_and_broken_header(tmp_path):
    path = write(tmp_path / "broken.off", off_text(CUBE_V, CUBE_F, header="OFF"))  # "OFF8 6 0"
    assert path.read_text().startswith("OFF8 6 0\n")
    np.testing.assert_array_equal(read_off(path), np.array(CUBE_V, dtype=np.float32))
    assert read_off(path, n_samples=10).shape == (10, 3)


def test_off_errors(tmp_path):
    bad = write(tmp_path / "range.off", off_text(CUBE_V, CUBE_F[:-1] + [(1, 5, 8, 3)]))
    with pytest.raises(PointFileError, match="range.off: line .*vertex 8, but there are only 8"):
        read_off(bad, n_samples=10)
    cut = write(tmp_path / "cut.off", off_text(CUBE_V, CUBE_F).rsplit("\n", 3)[0])
    with pytest.raises(PointFileError, match="cut.off: truncated OFF data"):
        read_off(cut)
    hdr = write(tmp_path / "hdr.off", "OFF\nabc 6 0\n")
    with pytest.raises(PointFileError, match="hdr.off: malformed OFF header"):
        read_off(hdr)


# ----------------------------------------------------------------------------- NPY and text


def test_npy(tmp_path):
    np.save(tmp_path / "a.npy", XYZ.astype(np.float64))
    np.testing.assert_array_equal(read_npy(tmp_path / "a.npy"), XYZ)
    np.save(tmp_path / "b.npy", np.concatenate([XYZ, NRM, XYZ[:, :1]], axis=1))  # 7 columns
    np.testing.assert_array_equal(read_npy(tmp_path / "b.npy"), XYZ)  # columns 3: not named: not read
    out = read_npy(tmp_path / "b.npy", columns="xyz+normals")
    np.testing.assert_array_equal(out, np.concatenate([XYZ, NRM], axis=1))
    np.save(tmp_path / "c.npy", np.arange(12, dtype=np.int32).reshape(4, 3))
    assert read_points(tmp_path / "c.npy").dtype == np.float32
    np.save(tmp_path / "obj.npy", np.array([[1, 2, "x"]], dtype=object), allow_pickle=True)
    with pytest.raises(PointFileError, match="obj.npy"):
        read_npy(tmp_path / "obj.npy")


def test_txt_comma_six_columns(tmp_path):
    rows = "".join(",".join(f"{v:.9g}" for v in [*p, *n]) + "\n" for p, n in zip(XYZ, NRM))
    path = write(tmp_path / "chair_0001.txt", rows)
    np.testing.assert_array_equal(read_points(path), XYZ)
    out = read_points(path, columns="xyz+normals")
    np.testing.assert_array_equal(out, np.concatenate([XYZ, NRM], axis=1))


def test_txt_space_comments_blank_lines(tmp_path):
    rows = "# header comment\n\n" + "".join("  ".join(f"{v:.9g}" for v in p) + "\n\n" for p in XYZ)
    np.testing.assert_array_equal(read_points(write(tmp_path / "a.xyz", rows)), XYZ)


def test_pts_count_line_and_csv_header(tmp_path):
    rows = "".join(" ".join(f"{v:.9g}" for v in p) + "\n" for p in XYZ)
    np.testing.assert_array_equal(read_points(write(tmp_path / "a.pts", "4\n" + rows)), XYZ)
    with pytest.raises(PointFileError, match="b.pts: the count line says 5 points"):
        read_points(write(tmp_path / "b.pts", "5\n" + rows))
    csv = "id,z,y,x\n" + "".join(f"{i},{p[2]:.9g},{p[1]:.9g},{p[0]:.9g}\n" for i, p in enumerate(XYZ))
    np.testing.assert_array_equal(read_txt(write(tmp_path / "c.csv", csv)), XYZ)
    with pytest.raises(PointFileError, match="ragged.txt: line 2: expected 3 values, got 2"):
        read_txt(write(tmp_path / "ragged.txt", "1 2 3\n4 5\n"))


# ----------------------------------------------------------------------------- column meaning

RGB = np.array([[255, 0, 0], [0, 128, 255], [12, 34, 56], [200, 200, 200]], dtype=np.float32)


def _headerless(path: Path, table: np.ndarray) -> Path:
    if path.suffix == ".npy":
        np.save(path, table)
        return path
    sep = "," if path.suffix == ".csv" else " "
    head = f"{len(table)}\n" if path.suffix == ".pts" else ""
    return write(path, head + "".join(sep.join(repr(float(v)) for v in row) + "\n" for row in table))


@pytest.mark.parametrize("suffix", [".npy", ".txt", ".xyz", ".pts", ".csv"])
def test_headerless_six_columns_are_read_as_named(tmp_path, suffix):
    """x y z r g b is never read as x y z nx ny nz: further columns are read only when named."""
    rgb = _headerless(tmp_path / f"rgb{suffix}", np.concatenate([XYZ, RGB], axis=1))
    nrm = _headerless(tmp_path / f"nrm{suffix}", np.concatenate([XYZ, NRM], axis=1))
    np.testing.assert_array_equal(read_points(rgb), XYZ)  # default: colours are not normals
    np.testing.assert_array_equal(read_points(rgb, columns="xyz+rgb"), XYZ)
    np.testing.assert_array_equal(read_points(nrm), XYZ)
    both = np.concatenate([XYZ, NRM], axis=1)
    for columns in ("xyz+normals", "xyz+normal", "x,y,z,nx,ny,nz", "[x, y, z, nx, ny, nz]",
                    ["x", "y", "z", "normal_x", "normal_y", "normal_z"]):
        np.testing.assert_array_equal(read_points(nrm, columns=columns), both)
    shuffled = _headerless(tmp_path / f"shuf{suffix}", np.concatenate([RGB, NRM[:, ::-1], XYZ[:, [2, 0, 1]]], 1))
    out = read_points(shuffled, columns="r g b nz ny nx z x y")
    np.testing.assert_array_equal(out, both)
    msg = f"rgb{suffix}: has no normals: the columns x,y,z,r,g,b,nx,ny,nz are 9, the file has 6"
    with pytest.raises(PointFileError, match=msg):
        read_points(rgb, columns="x,y,z,r,g,b,nx,ny,nz")


def test_headered_files_name_their_columns(tmp_path):
    """PCD / PLY / CSV colour fields are not normals, with or without a columns option."""
    rows = "".join(" ".join(f"{v:.9g}" for v in [*p, *c]) + "\n" for p, c in zip(XYZ, RGB))
    pcd = write(tmp_path / "c.pcd", pcd_header(["x", "y", "z", "r", "g", "b"], [4] * 6, "FFFFFF", [1] * 6, 4,
                                               "ascii") + rows.encode())
    props = [("float", n) for n in "xyz"] + [("uchar", n) for n in ("red", "green", "blue")]
    ply = write(tmp_path / "c.ply", ply_header("ascii", props) + rows.encode())
    csv = write(tmp_path / "c.csv", "x,y,z,red,green,blue\n" + rows.replace(" ", ","))
    for path in (pcd, ply, csv):
        for columns in (None, "xyz+normals", "xyz+rgb"):
            np.testing.assert_array_equal(read_points(path, columns=columns), XYZ)
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["rgb"] = *XYZ.T, 4.2108e06
    packed = write(tmp_path / "p.pcd", pcd_header(["x", "y", "z", "rgb"], [4] * 4, "FFFF", [1] * 4, 4, "binary")
                   + rec.tobytes())
    np.testing.assert_array_equal(read_points(packed), XYZ)


@pytest.mark.parametrize("columns,problem", [
    ("xyzn", "unknown preset"), ("xyz+nrm", "unknown preset"), ("x,y", "no z column"),
    ("x,y,z,nx,ny", "normals need all of nx ny nz"),
    ("x,x,y,z", "column 'x' named twice"), ("x,y,z,1", "'1' is not a column name"), (3, "no column names"),
    ("", "no column names"), (["x", "y", "z", 4], "'4' is not a column name"), (["x", None], "no column names"),
])  # fmt: skip
def test_bad_columns_option(tmp_path, columns, problem):
    path = _headerless(tmp_path / "a.npy", np.concatenate([XYZ, NRM], axis=1))
    with pytest.raises(ValueError, match=re.escape(f"columns={columns!r}: {problem}; use one of xyz, xyz+normals")):
        read_points(path, columns=columns)
    with pytest.raises(ValueError, match=re.escape(f"--columns={columns!r}: {problem}")):
        pio.parse_columns(columns, "--columns")


def test_parse_columns_presets_and_lists():
    assert pio.parse_columns(None) is None
    assert pio.parse_columns("XYZ+RGB") == ("x", "y", "z", "r", "g", "b")
    assert pio.parse_columns(" x y z intensity ") == ("x", "y", "z", "intensity")
    assert pio.parse_columns(["X", "Y", "Z", "_", "_"]) == ("x", "y", "z", "_", "_")


def test_folder_dataset_columns(tmp_path):
    from pointenet.data.spec import build_dataset

    table = np.concatenate([XYZ, NRM], axis=1)
    for i in range(2):
        d = tmp_path / f"cls{i}" / "train"
        d.mkdir(parents=True)
        np.save(d / "a.npy", table)
    plain = build_dataset(f"folder:{tmp_path}", "train", 4, val_fraction=0.0)
    named = build_dataset(f"folder:{tmp_path}", "train", 4, val_fraction=0.0, columns="xyz+normals")
    assert plain[0]["points"].shape == (4, 3) and named[0]["points"].shape == (4, 6)
    np.testing.assert_array_equal(sorted(named[0]["points"][:, 3:].numpy().tolist()), sorted(NRM.tolist()))
    with pytest.raises(ValueError, match="data.columns='xyz\\+nrm'"):
        build_dataset(f"folder:{tmp_path}", "train", 4, columns="xyz+nrm")


# ----------------------------------------------------------------------------- data past the declared size


def _one_more_record(fmt: str) -> tuple[bytes, bytes]:
    """(a valid file of the 4 XYZ points in ``fmt``, the bytes of one more point in that encoding)."""
    xyz3 = ("xyz", [4] * 3, "FFF", [1] * 3)
    if fmt == "pcd-binary":
        return pcd_header(*xyz3, 4, "binary") + XYZ.tobytes(), XYZ[:1].tobytes()
    if fmt == "pcd-ascii":
        return pcd_header(*xyz3, 4, "ascii") + b"1 2 3\n" * 4, b"1 2 3\n"
    if fmt == "pcd-compressed":
        cols = XYZ.T.copy().tobytes()
        return pcd_header(*xyz3, 4, "binary_compressed") + compressed_body(lzf_literal(cols), len(cols)), b"\x00"
    props = [("float", n) for n in "xyz"]
    face = "element face 1\nproperty list uchar int vertex_indices\n"
    if fmt == "ply-ascii":
        return ply_header("ascii", props, after=face) + b"1 2 3\n" * 4 + b"3 0 1 2\n", b"3 0 1 3\n"
    endian = "<" if fmt == "ply-le" else ">"
    kind = "binary_little_endian" if fmt == "ply-le" else "binary_big_endian"
    tri = struct.pack(endian + "B3i", 3, 0, 1, 2)
    return ply_header(kind, props, after=face) + XYZ.astype(endian + "f4").tobytes() + tri, tri


EXTRA_FORMATS = ["pcd-binary", "pcd-compressed", "pcd-ascii", "ply-ascii", "ply-le", "ply-be"]


@pytest.mark.parametrize("fmt", EXTRA_FORMATS)
def test_more_data_than_declared_is_rejected(tmp_path, fmt):
    """Binary files with data past the header's size are rejected as ASCII ones are."""
    valid, record = _one_more_record(fmt)
    suffix = ".pcd" if fmt.startswith("pcd") else ".ply"
    exact = write(tmp_path / f"exact{suffix}", valid)
    assert read_points(exact).shape == (4, 3)
    longer = write(tmp_path / f"longer{suffix}", valid + record)
    with pytest.raises(PointFileError, match=f"longer{suffix}: .*(declares|says)"):
        read_points(longer)
    if "ascii" not in fmt:
        assert read_points(write(tmp_path / f"eol{suffix}", valid + b"\n")).shape == (4, 3)  # a line ending


def test_more_data_than_declared_messages(tmp_path):
    valid, record = _one_more_record("pcd-binary")
    msg = ("big.pcd: more data than the header declares: 60 bytes of binary data, the header declares "
           "POINTS 4 x 12 bytes = 48 bytes")
    with pytest.raises(PointFileError, match=msg):
        read_points(write(tmp_path / "big.pcd", valid + record))
    valid, record = _one_more_record("ply-le")
    msg = ("big.ply: more data than the header declares: 75 bytes of binary data, the header declares "
           "elements of 61 bytes")  # 4 x 12 vertex bytes + 13 face bytes; then 13 more and a line ending
    with pytest.raises(PointFileError, match=msg):
        read_points(write(tmp_path / "big.ply", valid + record + b"\n"))
    np.save(tmp_path / "big.npy", XYZ)
    (tmp_path / "big.npy").write_bytes((tmp_path / "big.npy").read_bytes() + XYZ[:1].tobytes())
    with pytest.raises(PointFileError, match=r"big.npy: more data than the header declares: 60 bytes .*\[4, 3\]"):
        read_points(tmp_path / "big.npy")
    off = write(tmp_path / "big.off", off_text(CUBE_V, CUBE_F) + "3 0 1 2\n")
    with pytest.raises(PointFileError, match="big.off: more data than the header declares: 15 lines"):
        read_points(off)


def test_ply_list_rows_of_varying_length(tmp_path):
    """Faces of 3 and 4 vertices (the row-by-row walk) in every encoding, and data past them."""
    props = [("float", n) for n in "xyz"]
    face = "element face 2\nproperty list uchar int vertex_indices\nproperty float quality\n"
    ascii_rows = "".join(" ".join(f"{v:.9g}" for v in p) + "\n" for p in XYZ) + "3 0 1 2 0.5\n4 0 1 2 3 1.5\n"
    files = {"ascii": ply_header("ascii", props, after=face) + ascii_rows.encode()}
    for kind, e in (("binary_little_endian", "<"), ("binary_big_endian", ">")):
        faces = struct.pack(e + "B3if", 3, 0, 1, 2, 0.5) + struct.pack(e + "B4if", 4, 0, 1, 2, 3, 1.5)
        files[kind] = ply_header(kind, props, after=face) + XYZ.astype(e + "f4").tobytes() + faces
    for kind, data in files.items():
        np.testing.assert_array_equal(read_ply(write(tmp_path / f"{kind}.ply", data)), XYZ)
        with pytest.raises(PointFileError, match=f"{kind}_long.ply: more data than the header declares"):
            read_ply(write(tmp_path / f"{kind}_long.ply", data + b"7 8\n"))


# ----------------------------------------------------------------------------- writers and dispatch


@pytest.mark.parametrize("writer,suffix", [(write_pcd, ".pcd"), (write_ply, ".ply")])
@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("channels", [3, 6])
def test_writer_round_trip(tmp_path, writer, suffix, binary, channels):
    pts = np.random.default_rng(0).normal(size=(50, channels)).astype(np.float32)
    path = writer(tmp_path / f"rt{suffix.upper()}", pts, binary=binary)
    np.testing.assert_array_equal(read_points(path), pts)


def test_writer_rejects_bad_points(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        write_pcd(tmp_path / "x.pcd", np.zeros((5, 4)))
    with pytest.raises(ValueError, match="NaN"):
        write_ply(tmp_path / "x.ply", np.full((5, 3), np.nan))


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("suffix", SUPPORTED_SUFFIXES)
def test_empty_file(tmp_path, suffix):
    path = write(tmp_path / f"empty{suffix}", b"")
    with pytest.raises(PointFileError, match=f"empty{suffix}: .*contains no points"):
        read_points(path)


def test_truncated_binary_pcd(tmp_path):
    head = pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 1024, "binary")
    path = write(tmp_path / "bunny.pcd", head + bytes(100))
    msg = "bunny.pcd: truncated binary data: expected 12288 bytes, got 100"
    with pytest.raises(PointFileError, match=msg):
        read_points(path)
    head = pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 2, "binary_compressed")
    comp = write(tmp_path / "comp.pcd", head + b"\x10\x00")
    with pytest.raises(PointFileError, match="comp.pcd: truncated binary_compressed"):
        read_points(comp)


@pytest.mark.parametrize("kind", ["ascii", "binary"])
def test_header_only(tmp_path, kind):
    path = write(tmp_path / f"hdr_{kind}.pcd", pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 5, kind))
    with pytest.raises(PointFileError, match=f"hdr_{kind}.pcd: truncated"):
        read_points(path)
    zero = write(tmp_path / "zero.pcd", pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 0, kind))
    with pytest.raises(PointFileError, match="zero.pcd: contains no points"):
        read_points(zero)
    ply = write(tmp_path / "hdr.ply", ply_header("ascii", [("float", "x"), ("float", "y"), ("float", "z")]))
    with pytest.raises(PointFileError, match="hdr.ply: truncated"):
        read_points(ply)


def test_nan_values(tmp_path):
    rows = "1 2 3\nnan 0 0\n4 inf 6\n"
    head = pcd_header("xyz", [4] * 3, "FFF", [1] * 3, 3, "ascii")
    pcd = write(tmp_path / "nan.pcd", head + rows.encode())
    txt = write(tmp_path / "nan.txt", rows)
    np.save(tmp_path / "nan.npy", np.array([[1, 2, 3], [np.nan, 0, 0], [4, np.inf, 6]]))
    ply = write(tmp_path / "nan.ply", ply_header("ascii", [("float", "x"), ("float", "y"), ("float", "z")])
                .replace(b"vertex 4", b"vertex 3") + rows.encode())  # fmt: skip
    for path in (pcd, txt, tmp_path / "nan.npy", ply):
        with pytest.raises(PointFileError, match=f"{path.name}: 2 of 3 points have non-finite values"):
            read_points(path)


def test_wrong_suffix_and_missing_file(tmp_path):
    msg = r"mesh.obj: unsupported file suffix '.obj'; supported: .pcd, .ply"
    with pytest.raises(PointFileError, match=msg):
        read_points(write(tmp_path / "mesh.obj", "v 1 2 3\n"))
    with pytest.raises(PointFileError, match="nothere.pcd: no such file"):
        read_points(tmp_path / "nothere.pcd")
    with pytest.raises(PointFileError, match="nothere.off: no such file"):
        read_off(tmp_path / "nothere.off", 10)


def test_npy_wrong_shape(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros((10, 2), dtype=np.float32))
    msg = r"flat.npy: expected an array of shape \[N, C\] with C >= 3, got shape \[10, 2\]"
    with pytest.raises(PointFileError, match=msg):
        read_points(tmp_path / "flat.npy")


def test_point_file_error_is_value_error():
    assert issubclass(PointFileError, ValueError)


# ----------------------------------------------------------------------------- real data


def test_real_modelnet10_chair():
    files = sorted((MODELNET10 / "chair" / "train").glob("*.pcd")) if MODELNET10.is_dir() else []
    if not files:
        pytest.skip(f"real data not found under {MODELNET10}")
    pts = read_points(files[0])
    assert pts.shape == (1024, 3) and pts.dtype == np.float32
    assert np.isfinite(pts).all()
