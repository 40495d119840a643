"""Point cloud file readers and writers, numpy only.

Every reader returns a ``float32`` array of shape ``[N, C]``: ``C == 3`` (x, y, z) or ``C == 6``
(x, y, z, nx, ny, nz) when the file carries normals. Every problem with a file (missing, empty,
malformed header, truncated data, more data than the header declares, non-finite values, ...)
raises :class:`PointFileError`, whose message starts with the file path, e.g. ``"bunny.pcd:
truncated binary data: expected 12288 bytes, got 100"``. Every loop is bounded by the size of the
file. (A text file cut in the middle of its last number cannot be told from a complete one.)

Formats (dispatch on the suffix, case-insensitive, in :func:`read_points`):

* ``.pcd``: PCL v0.7 point cloud data; ``DATA ascii``, ``binary`` and ``binary_compressed``
  (LZF, fields stored column-wise). Fields ``x y z`` plus ``normal_x normal_y normal_z``
  (or ``nx ny nz``) are read, every other field (``rgb``, ``intensity``, ...) is ignored.
  Binary data are little-endian.
* ``.ply``: ascii, binary_little_endian and binary_big_endian; the ``vertex`` element's
  ``x y z`` (+ ``nx ny nz``); other properties (``red green blue``, ...) and elements (faces,
  ...) are read past and ignored.
* ``.off``: ASCII OFF meshes (also ``COFF``/``NOFF``/``CNOFF`` and the broken ``OFF490 518 0``
  header of ModelNet); vertices (with normals for ``NOFF``), or ``n_samples`` points sampled
  area-uniformly on the faces.
* ``.npy``: numeric arrays ``[N, C]``, ``C >= 3``.
* ``.txt``, ``.xyz``, ``.pts``, ``.csv``: one point per row, whitespace- or comma-separated,
  ``>= 3`` columns; ``#`` comment lines and blank lines are skipped; an optional first line
  holding a single integer point count (PTS) or a row of column names (CSV) is understood.

Column meaning. PCD, PLY, OFF and text files with a row of column names say what their columns
hold, and normals are read by name only: colours are never taken for normals. ``.npy`` and text
files without a name row do not: their first three columns are x, y, z and further columns are
*not* read unless the ``columns`` option (:func:`parse_columns`) names them, e.g.
``columns="xyz+normals"`` for ModelNet40's ``normal_resampled`` files (x y z nx ny nz) or
``columns="xyz+rgb"`` (x y z r g b: read as xyz). Files with a header ignore ``columns``.

Sizes. The data must match what the header declares (PCD ``POINTS``, PLY elements, ``.npy``
shape, OFF counts): data cut short and data going on past the declared size are both errors
naming the declared and found sizes; after binary data one trailing line ending is allowed.
"""

from __future__ import annotations

import io
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "PointFileError",
    "SUPPORTED_SUFFIXES",
    "COLUMN_PRESETS",
    "parse_columns",
    "read_points",
    "read_pcd",
    "read_ply",
    "read_off",
    "read_npy",
    "read_txt",
    "write_pcd",
    "write_ply",
]

PathLike = str | os.PathLike

SUPPORTED_SUFFIXES: tuple[str, ...] = (".pcd", ".ply", ".off", ".npy", ".txt", ".xyz", ".pts", ".csv")

_NORMAL_NAMES = (("normal_x", "normal_y", "normal_z"), ("nx", "ny", "nz"))

COLUMN_PRESETS = {
    "xyz": ("x", "y", "z"),
    "xyz+normals": ("x", "y", "z", "nx", "ny", "nz"),
    "xyz+rgb": ("x", "y", "z", "r", "g", "b"),
}
_PRESET_ALIASES = {"xyz+normal": "xyz+normals"}

Columns = str | Sequence[str] | None


class PointFileError(ValueError):
    """A point cloud file is missing, malformed, truncated or holds invalid values.

    The message always starts with the file path and then names the problem.
    """


# ----------------------------------------------------------------------------- shared helpers


def _err(path: PathLike, problem: str) -> PointFileError:
    return PointFileError(f"{os.fspath(path)}: {problem}")


def _read_bytes(path: PathLike) -> bytes:
    """The whole file; ``PointFileError`` when it is missing, unreadable or empty."""
    p = Path(path)
    if not p.exists():
        raise _err(path, "no such file")
    if not p.is_file():
        raise _err(path, "not a regular file")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise _err(path, f"cannot read file ({e.strerror or e})") from None
    if not data or data.isspace():
        raise _err(path, "empty file: contains no points")
    return data


def _decode(path: PathLike, data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise _err(path, f"not a text file (invalid UTF-8 at byte {e.start})") from None


def _text_lines(text: str, inline_comments: bool = False, first_lineno: int = 1) -> list[tuple[int, str]]:
    """``(line number, stripped line)`` for every line that is neither blank nor a comment."""
    out = []
    for no, line in enumerate(text.splitlines(), first_lineno):
        if inline_comments:
            line = line.split("#", 1)[0]
        line = line.strip()
        if line and not line.startswith("#"):
            out.append((no, line))
    return out


def _split(line: str) -> list[str]:
    """Comma-separated when the line has a comma, else whitespace-separated."""
    if "," in line:
        return [t.strip() for t in line.split(",")]
    return line.split()


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _to_float(path: PathLike, tokens: Sequence[str], where: str) -> np.ndarray:
    """Parse tokens into a float64 array ``[len(tokens)]``; the error names the bad token."""
    try:
        return np.fromiter(map(float, tokens), dtype=np.float64, count=len(tokens))
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise _err(path, f"{where}: cannot parse {bad!r} as a number") from None


def _rows_to_array(
    path: PathLike, lines: list[tuple[int, str]], width: int, exact: bool = True
) -> np.ndarray:
    """Parse text rows into float64 ``[len(lines), width]``; ``exact=False`` drops extra columns."""
    flat: list[str] = []
    for no, line in lines:
        toks = _split(line)
        if (len(toks) != width) if exact else (len(toks) < width):
            need = f"{width}" if exact else f"at least {width}"
            raise _err(path, f"line {no}: expected {need} values, got {len(toks)}")
        flat.extend(toks[:width])
    try:
        return np.fromiter(map(float, flat), dtype=np.float64, count=len(flat)).reshape(-1, width)
    except ValueError:
        for no, line in lines:
            for tok in _split(line)[:width]:
                if not _is_float(tok):
                    raise _err(path, f"line {no}: cannot parse {tok!r} as a number") from None
        raise


def _select(
    path: PathLike, names: Sequence[str], what: str = "field"
) -> tuple[list[int], list[int] | None]:
    """Indices of x, y, z (required) and of the normals (``None`` when absent) among ``names``."""
    index = {}
    for i, name in enumerate(names):
        index.setdefault(name.lower(), i)
    missing = [a for a in "xyz" if a not in index]
    if missing:
        listed = " ".join(names[:20]) + (" ..." if len(names) > 20 else "")
        raise _err(path, f"no {'/'.join(missing)} {what} (has: {listed or 'none'})")
    xyz = [index[a] for a in "xyz"]
    for trio in _NORMAL_NAMES:
        if all(n in index for n in trio):
            return xyz, [index[n] for n in trio]
    return xyz, None


def parse_columns(columns: Columns, option: str = "columns") -> tuple[str, ...] | None:
    """Names of the leading columns of headerless files (``.npy``, text without a name row).

    Args:
        columns: ``None`` (x, y, z in the first three columns, further columns not read), a preset
            of :data:`COLUMN_PRESETS` (``xyz``, ``xyz+normals``, ``xyz+rgb``), or column names as a
            list or a comma/space separated string, e.g. ``"x,y,z,nx,ny,nz"`` or
            ``["x", "y", "z", "intensity"]``. ``x y z`` are required; normals are ``nx ny nz``
            (or ``normal_x normal_y normal_z``), all three or none; other names are read past.
            Columns after the named ones are ignored.
        option: how the caller spells the option, for the error message (``data.columns``, ...).

    Returns:
        The lower-case names, or ``None`` for ``None``.

    Raises:
        ValueError: an unknown preset, a bad or repeated name, no x/y/z, an incomplete normal trio.
    """
    if columns is None:
        return None
    if isinstance(columns, str):
        text = columns.strip().strip("[]").strip().lower()
        text = _PRESET_ALIASES.get(text, text)
        names = COLUMN_PRESETS.get(text) or tuple(t for t in re.split(r"[,\s]+", text) if t)
        if len(names) == 1:
            raise ValueError(f"{option}={columns!r}: unknown preset; use one of {', '.join(COLUMN_PRESETS)} "
                             "or column names such as x,y,z,nx,ny,nz")
    elif isinstance(columns, (list, tuple)) and all(isinstance(c, (str, int, float)) for c in columns):
        names = tuple(str(c).strip().lower() for c in columns)  # YAML reads [x, y, z, 1] with an int
    else:
        names = ()
    problem = _columns_problem(names)
    if problem:
        presets = ", ".join(COLUMN_PRESETS)
        raise ValueError(f"{option}={columns!r}: {problem}; use one of {presets} or column names such as "
                         "x,y,z,nx,ny,nz")
    return names


def _columns_problem(names: tuple[str, ...]) -> str | None:
    """What is wrong with a list of column names, or ``None``."""
    if not names:
        return "no column names"
    bad = [n for n in names if not _NAME.fullmatch(n)]
    if bad:
        return f"{bad[0]!r} is not a column name"
    meaningful = [n for n in names if n in ("x", "y", "z") or any(n in trio for trio in _NORMAL_NAMES)]
    twice = sorted({n for n in meaningful if meaningful.count(n) > 1})
    if twice:
        return f"column {twice[0]!r} named twice"
    missing = [a for a in "xyz" if a not in names]
    if missing:
        return f"no {'/'.join(missing)} column"
    for trio in _NORMAL_NAMES:
        if 0 < sum(n in names for n in trio) < 3:
            return f"normals need all of {' '.join(trio)}"
    return None


def _headerless(
    path: PathLike, width: int, names: tuple[str, ...] | None
) -> tuple[list[int], list[int] | None]:
    """Indices of x, y, z and of the normals in a headerless table ``[N, width]`` named by ``names``."""
    names = names or COLUMN_PRESETS["xyz"]
    if width < len(names):
        normal = {n for trio in _NORMAL_NAMES for n in trio}
        lack = "has no normals: " if normal & set(names[width:]) else ""
        raise _err(path, f"{lack}the columns {','.join(names)} are {len(names)}, the file has {width}")
    return _select(path, names, "column")


def _reject_extra(path: PathLike, extra: bytes, found: str, declared: str) -> None:
    """Data past the declared size (other than one trailing line ending) is an error."""
    if extra and extra not in (b"\n", b"\r\n"):
        raise _err(path, f"more data than the header declares: {found}, the header declares {declared}")


def _stack(columns: Sequence[np.ndarray], idx: Sequence[int]) -> np.ndarray:
    """Columns ``[N]`` picked by ``idx`` stacked into ``[N, len(idx)]``."""
    return np.stack([columns[i] for i in idx], axis=1)


def _finish(path: PathLike, xyz: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """Stack ``xyz [N, 3]`` (+ ``normals [N, 3]``) into float32 ``[N, 3 or 6]``; reject empty/non-finite."""
    n = len(xyz)
    if n == 0:
        raise _err(path, "contains no points")
    pts = np.empty((n, 3 if normals is None else 6), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        pts[:, :3] = xyz
        if normals is not None:
            pts[:, 3:] = normals
    bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
    if bad:
        raise _err(path, f"{bad} of {n} points have non-finite values (NaN/inf, or beyond float32 range)")
    return pts


# ----------------------------------------------------------------------------------- dispatch


def read_points(
    path: PathLike, n_samples: int | None = None, seed: int = 0, columns: Columns = None
) -> np.ndarray:
    """Read a point cloud file of any supported format, chosen by its suffix (case-insensitive).

    Args:
        path: a file ending in one of :data:`SUPPORTED_SUFFIXES`.
        n_samples: for meshes (``.off`` with faces) the number of points sampled on the surface;
            ``None`` returns the vertices. Point formats always return all their points.
        seed: seed of ``np.random.default_rng`` for the surface sampling.
        columns: meaning of the columns of headerless files (``.npy``, text without a name row),
            see :func:`parse_columns`; ``None`` reads x, y, z only. Checked for every file,
            used by headerless ones only.

    Returns:
        ``float32`` array ``[N, 3]`` (x, y, z) or ``[N, 6]`` (x, y, z, nx, ny, nz).

    Raises:
        PointFileError: unsupported suffix, missing/empty/malformed/truncated file, non-finite values.
        ValueError: a bad ``columns`` or ``n_samples``.
    """
    _check_n_samples(n_samples)
    names = parse_columns(columns)
    suffix = Path(path).suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        supported = ", ".join(SUPPORTED_SUFFIXES)
        raise _err(path, f"unsupported file suffix {suffix or '(none)'!r}; supported: {supported}")
    if suffix == ".off":
        return read_off(path, n_samples, seed)
    if suffix == ".pcd":
        return read_pcd(path)
    if suffix == ".ply":
        return read_ply(path)
    return (read_npy if suffix == ".npy" else read_txt)(path, names)


def _check_n_samples(n_samples: int | None) -> None:
    if n_samples is None:
        return
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer or None, got {n_samples!r}")


# ---------------------------------------------------------------------------------------- PCD

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PCD_TYPES = {
    ("F", 4): "<f4", ("F", 8): "<f8",
    ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
    ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
}  # fmt: skip


@dataclass
class _PcdLayout:
    names: list[str]
    dtypes: list[str]  # numpy base dtype per field
    counts: list[int]
    points: int
    data: str  # ascii | binary | binary_compressed

    @property
    def point_size(self) -> int:
        return sum(np.dtype(d).itemsize * c for d, c in zip(self.dtypes, self.counts))


def read_pcd(path: PathLike) -> np.ndarray:
    """Read a PCL ``.pcd`` file (v0.7 header; ``DATA ascii``, ``binary`` or ``binary_compressed``).

    Fields ``x y z`` are required; ``normal_x normal_y normal_z`` (or ``nx ny nz``) are returned
    when all three are present; other fields (rgb, intensity, ...) are ignored.

    Returns:
        ``float32`` array ``[POINTS, 3]`` or ``[POINTS, 6]`` (with normals).
    """
    data = _read_bytes(path)
    header, start = _pcd_header(path, data)
    layout = _pcd_layout(path, header)
    xyz, normals = _select(path, layout.names)
    for i in xyz + (normals or []):
        if layout.counts[i] != 1:
            raise _err(path, f"field {layout.names[i]!r} has COUNT {layout.counts[i]}, expected 1")
    if layout.points == 0:
        raise _err(path, "contains no points (POINTS 0)")
    if layout.data == "ascii":
        fields = _pcd_ascii(path, data, start, layout)
    elif layout.data == "binary":
        fields = _pcd_binary(path, data, start, layout)
    else:
        fields = _pcd_compressed(path, data, start, layout)
    cols = [f[:, 0] for f in fields]
    return _finish(path, _stack(cols, xyz), _stack(cols, normals) if normals else None)


def _pcd_header(path: PathLike, data: bytes) -> tuple[dict, int]:
    """Header lines up to and including DATA as ``{KEY: [tokens]}``, and the byte offset of the data."""
    header: dict = {}
    pos = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        raw, pos = data[pos:end], end + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise _err(path, "malformed PCD header: non-ASCII bytes before the DATA line") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key not in _PCD_KEYS:
            raise _err(path, f"malformed PCD header: unexpected line {line[:40]!r}")
        if key in header:
            raise _err(path, f"malformed PCD header: {key} appears twice")
        header[key] = values
        if key == "DATA":
            return header, min(pos, len(data))
    raise _err(path, "malformed PCD header: no DATA line")


def _pcd_ints(path: PathLike, header: dict, key: str) -> list[int]:
    try:
        values = [int(v) for v in header[key]]
    except ValueError:
        values = [-1]
    if not values or min(values) < 0:
        got = " ".join(header[key])
        raise _err(path, f"malformed PCD header: {key} must be non-negative integers, got {got!r}")
    return values


def _pcd_scalar(path: PathLike, header: dict, key: str, default: int | None = None) -> int:
    if key not in header and default is not None:
        return default
    values = _pcd_ints(path, header, key)
    if len(values) != 1:
        raise _err(path, f"malformed PCD header: {key} must be a single integer")
    return values[0]


def _pcd_layout(path: PathLike, header: dict) -> _PcdLayout:
    """Validate the header and describe the point record."""
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if key not in header:
            raise _err(path, f"malformed PCD header: no {key} line")
    names = header["FIELDS"]
    sizes = _pcd_ints(path, header, "SIZE")
    counts = _pcd_ints(path, header, "COUNT") if "COUNT" in header else [1] * len(names)
    types = [t.upper() for t in header["TYPE"]]
    if not names or not len(names) == len(sizes) == len(types) == len(counts):
        lens = f"{len(names)}/{len(sizes)}/{len(types)}/{len(counts)}"
        raise _err(path, f"malformed PCD header: FIELDS/SIZE/TYPE/COUNT lengths differ ({lens})")
    if min(counts) < 1:
        raise _err(path, "malformed PCD header: COUNT values must be at least 1")
    dtypes = []
    for name, t, s in zip(names, types, sizes):
        if (t, s) not in _PCD_TYPES:
            raise _err(path, f"malformed PCD header: field {name!r} has unsupported TYPE {t} SIZE {s}")
        dtypes.append(_PCD_TYPES[(t, s)])
    width, height = _pcd_scalar(path, header, "WIDTH"), _pcd_scalar(path, header, "HEIGHT", 1)
    points = _pcd_scalar(path, header, "POINTS", width * height)
    if points != width * height:
        raise _err(path, f"malformed PCD header: POINTS {points} != WIDTH {width} x HEIGHT {height}")
    viewpoint = header.get("VIEWPOINT", ["0"] * 7)
    if len(viewpoint) != 7 or not all(map(_is_float, viewpoint)):
        raise _err(path, "malformed PCD header: VIEWPOINT must be 7 numbers")
    kind = header["DATA"][0].lower() if len(header["DATA"]) == 1 else ""
    if kind not in ("ascii", "binary", "binary_compressed"):
        raise _err(path, f"malformed PCD header: unsupported DATA {' '.join(header['DATA'])!r}")
    return _PcdLayout([n.lower() for n in names], dtypes, counts, points, kind)


def _pcd_ascii(path: PathLike, data: bytes, start: int, layout: _PcdLayout) -> list[np.ndarray]:
    """Per field a float64 array ``[points, count]`` from ASCII rows."""
    first = data[:start].count(b"\n") + 1
    lines = _text_lines(_decode(path, data[start:]), first_lineno=first)
    if len(lines) < layout.points:
        raise _err(path, f"truncated ascii data: expected {layout.points} points, got {len(lines)}")
    if len(lines) > layout.points:
        raise _err(path, f"ascii data has {len(lines)} rows but the header says POINTS {layout.points}")
    table = _rows_to_array(path, lines, sum(layout.counts))
    bounds = np.cumsum([0] + layout.counts)
    return [table[:, a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _pcd_binary(path: PathLike, data: bytes, start: int, layout: _PcdLayout) -> list[np.ndarray]:
    """Per field an array ``[points, count]`` from interleaved little-endian records."""
    record = np.dtype([(f"f{i}", d, (c,)) for i, (d, c) in enumerate(zip(layout.dtypes, layout.counts))])
    expected, got = layout.points * record.itemsize, len(data) - start
    if got < expected:
        raise _err(path, f"truncated binary data: expected {expected} bytes, got {got}")
    declared = f"POINTS {layout.points} x {record.itemsize} bytes = {expected} bytes"
    _reject_extra(path, data[start + expected :], f"{got} bytes of binary data", declared)
    rec = np.frombuffer(data, dtype=record, count=layout.points, offset=start)
    return [rec[f"f{i}"].reshape(layout.points, -1) for i in range(len(layout.names))]


def _pcd_compressed(path: PathLike, data: bytes, start: int, layout: _PcdLayout) -> list[np.ndarray]:
    """Per field an array ``[points, count]`` from LZF-compressed, field-by-field (column-wise) data."""
    if len(data) - start < 8:
        got = len(data) - start
        raise _err(path, f"truncated binary_compressed data: expected an 8-byte size header, got {got} bytes")
    csize, usize = struct.unpack_from("<II", data, start)
    expected = layout.points * layout.point_size
    if usize != expected:
        raise _err(path, f"binary_compressed: uncompressed size is {usize} bytes, the fields need {expected}")
    if usize > 88 * csize + 1:  # LZF expands at most 264 bytes out of 3 in
        raise _err(path, f"binary_compressed: {csize} compressed bytes cannot hold {usize} bytes")
    body = data[start + 8 : start + 8 + csize]
    if len(body) < csize:
        raise _err(path, f"truncated binary_compressed data: expected {csize} bytes, got {len(body)}")
    found = f"{len(data) - start - 8} bytes of compressed data"
    _reject_extra(path, data[start + 8 + csize :], found, f"{csize} compressed bytes")
    try:
        raw = _lzf_decompress(body, usize)
    except ValueError as e:
        raise _err(path, f"corrupt LZF data: {e}") from None
    fields, offset = [], 0
    for d, c in zip(layout.dtypes, layout.counts):
        block = np.frombuffer(raw, dtype=d, count=layout.points * c, offset=offset)
        fields.append(block.reshape(layout.points, c))
        offset += np.dtype(d).itemsize * c * layout.points
    return fields


def _lzf_decompress(src: bytes, out_len: int) -> bytes:
    """Decompress LZF (liblzf format) ``src`` into exactly ``out_len`` bytes.

    Control byte ``c``: ``c < 32`` copies the next ``c + 1`` literal bytes; otherwise it is a
    back-reference of length ``(c >> 5) + 2`` (``c >> 5 == 7``: plus the next byte) to the offset
    ``((c & 31) << 8) + next byte + 1`` before the current output position (may overlap).
    Each iteration consumes input, so the loop is bounded by ``len(src)``.

    Raises:
        ValueError: the data are corrupt or do not decompress to exactly ``out_len`` bytes.
    """
    out = bytearray(out_len)
    ip = op = 0
    n = len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n:
                raise ValueError(f"literal run of {length} bytes at input byte {ip - 1} runs past the end")
            if op + length > out_len:
                raise ValueError(f"output exceeds the expected {out_len} bytes")
            out[op : op + length] = src[ip : ip + length]
            ip += length
            op += length
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise ValueError("back-reference length runs past the end of the input")
            length += src[ip]
            ip += 1
        if ip >= n:
            raise ValueError("back-reference offset runs past the end of the input")
        ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
        ip += 1
        length += 2
        if ref < 0:
            raise ValueError(f"back-reference to {-ref} bytes before the start of the output")
        if op + length > out_len:
            raise ValueError(f"output exceeds the expected {out_len} bytes")
        if op - ref >= length:
            out[op : op + length] = out[ref : ref + length]
        else:  # overlapping copy repeats the pattern byte by byte
            for k in range(length):
                out[op + k] = out[ref + k]
        op += length
    if op != out_len:
        raise ValueError(f"decompressed to {op} bytes, expected {out_len}")
    return bytes(out)


# ---------------------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_STRUCT_CHARS = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class _PlyProp:
    name: str
    dtype: str  # item type ("f4", ...)
    count_dtype: str | None = None  # set for list properties


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[_PlyProp] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype for p in self.props)


def read_ply(path: PathLike) -> np.ndarray:
    """Read a ``.ply`` file (ascii, binary_little_endian or binary_big_endian).

    Uses the ``vertex`` element's ``x y z`` (required) and ``nx ny nz`` (or ``normal_x ...``);
    its other properties (``red green blue``, ...) are ignored. Every element is read past (with
    or without list properties): the data must hold exactly what the header declares.

    Returns:
        ``float32`` array ``[n_vertex, 3]`` or ``[n_vertex, 6]`` (with normals).
    """
    data = _read_bytes(path)
    fmt, elements, start = _ply_header(path, data)
    vi = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if vi is None:
        raise _err(path, "no vertex element in the PLY header")
    vertex = elements[vi]
    names = [p.name if p.count_dtype is None else "" for p in vertex.props]
    xyz, normals = _select(path, names, "vertex property")
    if vertex.count == 0:
        raise _err(path, "contains no points (element vertex 0)")
    if fmt == "ascii":
        cols = _ply_ascii(path, data[start:], elements, vi)
    else:
        cols = _ply_binary(path, data, start, elements, vi, _PLY_FORMATS[fmt])
    return _finish(path, _stack(cols, xyz), _stack(cols, normals) if normals else None)


def _ply_header(path: PathLike, data: bytes) -> tuple[str, list[_PlyElement], int]:
    """Format, elements and the byte offset just after ``end_header``."""
    if not re.match(rb"ply\r?\n", data):
        raise _err(path, "not a PLY file (the first line must be 'ply')")
    fmt, elements, pos = None, [], data.find(b"\n") + 1
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise _err(path, "malformed PLY header: no end_header line")
        try:
            words = data[pos:end].decode("ascii").split()
        except UnicodeDecodeError:
            raise _err(path, "malformed PLY header: non-ASCII bytes before end_header") from None
        pos = end + 1
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            if fmt is None:
                raise _err(path, "malformed PLY header: no format line")
            return fmt, elements, pos
        fmt = _ply_header_line(path, words, fmt, elements)


def _ply_header_line(path: PathLike, words: list[str], fmt: str | None, elements: list[_PlyElement]):
    """Apply one header line (format/element/property) and return the format."""
    line = " ".join(words)
    if words[0] == "format" and len(words) == 3 and words[1] in _PLY_FORMATS:
        return words[1]
    if words[0] == "element" and len(words) == 3 and words[2].isdigit():
        elements.append(_PlyElement(words[1], int(words[2])))
        return fmt
    if words[0] == "property" and elements:
        if len(words) == 3 and words[1] in _PLY_TYPES:
            elements[-1].props.append(_PlyProp(words[2], _PLY_TYPES[words[1]]))
            return fmt
        if len(words) == 5 and words[1] == "list" and words[3] in _PLY_TYPES:
            count_type = _PLY_TYPES.get(words[2], "f")
            if count_type[0] not in "iu":
                raise _err(path, f"malformed PLY header: list count type must be an integer in {line!r}")
            elements[-1].props.append(_PlyProp(words[4], _PLY_TYPES[words[3]], count_type))
            return fmt
    raise _err(path, f"malformed PLY header: cannot parse line {line[:60]!r}")


def _ply_ascii(path: PathLike, data: bytes, elements: list[_PlyElement], keep: int) -> list[np.ndarray | None]:
    """Walk all ASCII elements; return float64 columns ``[count]`` of element ``keep``'s scalar properties."""
    tokens = _decode(path, data).split()
    pos, cols = 0, []
    for i, elem in enumerate(elements):
        pos, got = _ply_ascii_element(path, tokens, pos, elem, collect=i == keep)
        cols = got if i == keep else cols
    if pos != len(tokens):
        raise _err(path, f"more data than the header declares: {len(tokens)} ascii values, "
                         f"the header's elements hold {pos}")
    return cols


def _ply_ascii_element(path, tokens: list[str], pos: int, elem: _PlyElement, collect: bool):
    """Consume one element's tokens from ``pos``; return the new position and (if collecting) columns."""
    where = f"element {elem.name!r}"
    if not elem.has_lists:
        need = elem.count * len(elem.props)
        if pos + need > len(tokens):
            raise _err(path, f"truncated ascii data: {where} needs {need} values, got {len(tokens) - pos}")
        if not collect:
            return pos + need, []
        table = _to_float(path, tokens[pos : pos + need], where).reshape(elem.count, -1)
        return pos + need, [table[:, j] for j in range(len(elem.props))]
    fixed = _ply_ascii_fixed(tokens, pos, elem)
    if fixed is not None:
        end, width, scalars = fixed
        block = tokens[pos:end]
        if not collect:
            return end, []
        rows = [v for row in zip(*(block[s::width] for s in scalars)) for v in row]
        return end, _scalar_columns(path, rows, elem, where)
    rows: list[str] = []
    for _ in range(elem.count if elem.props else 0):  # every row consumes >= 1 token
        for prop in elem.props:
            if pos >= len(tokens):
                raise _err(path, f"truncated ascii data in {where}")
            if prop.count_dtype is None:
                rows.append(tokens[pos])
                pos += 1
                continue
            k = tokens[pos]
            if not k.isdigit():
                raise _err(path, f"{where}: bad list length {k!r} for property {prop.name!r}")
            pos += 1 + int(k)
    if pos > len(tokens):
        raise _err(path, f"truncated ascii data in {where}")
    return pos, _scalar_columns(path, rows, elem, where) if collect else []


def _ply_ascii_fixed(tokens: list[str], pos: int, elem: _PlyElement):
    """Fast path when every row's lists have the first row's lengths (e.g. all triangles).

    Returns ``(end position, tokens per row, offsets of the scalar tokens in a row)``, or ``None``
    when the rows differ (then they are walked one by one).
    """
    width, scalars, counts = 0, [], []
    for prop in elem.props:
        if prop.count_dtype is None:
            scalars.append(width)
            width += 1
            continue
        if pos + width >= len(tokens) or not tokens[pos + width].isdigit():
            return None
        counts.append((width, tokens[pos + width]))
        width += 1 + int(tokens[pos + width])
    end = pos + elem.count * width
    if end > len(tokens):
        return None
    block = tokens[pos:end]
    if any(block[c::width].count(k) != elem.count for c, k in counts):
        return None
    return end, width, scalars


def _scalar_columns(path, values: list, elem: _PlyElement, where: str) -> list[np.ndarray | None]:
    """Row-major scalar values -> one column per property (``None`` for list properties)."""
    scalars = [j for j, p in enumerate(elem.props) if p.count_dtype is None]
    if values and isinstance(values[0], str):
        table = _to_float(path, values, where)
    else:
        table = np.asarray(values, dtype=np.float64)
    table = table.reshape(elem.count, len(scalars))
    cols: list[np.ndarray | None] = [None] * len(elem.props)
    for c, j in enumerate(scalars):
        cols[j] = table[:, c]
    return cols


def _ply_binary(path: PathLike, data: bytes, pos: int, elements: list[_PlyElement], keep: int, endian: str):
    """Walk all binary elements from byte ``pos``; return columns ``[count]`` of element ``keep``'s scalars."""
    cols: list[np.ndarray | None] = []
    start = pos
    for i, elem in enumerate(elements):
        collect = i == keep
        if elem.has_lists:
            fixed = _ply_binary_fixed(data, pos, elem, endian)
            if fixed is None:
                pos, got = _ply_binary_rows(path, data, pos, elem, endian, collect)
                cols = got if collect else cols
                continue
            record = fixed
        else:
            record = np.dtype([(f"p{j}", endian + p.dtype) for j, p in enumerate(elem.props)])
        need, got = elem.count * record.itemsize, len(data) - pos
        if need > got:
            raise _err(path, f"truncated binary data: element {elem.name!r} needs {need} bytes, got {got}")
        if collect:
            rec = np.frombuffer(data, dtype=record, count=elem.count, offset=pos)
            cols = [rec[f"p{j}"] if p.count_dtype is None else None for j, p in enumerate(elem.props)]
        pos += need
    found = f"{len(data) - start} bytes of binary data"
    _reject_extra(path, data[pos:], found, f"elements of {pos - start} bytes")
    return cols


def _ply_binary_fixed(data: bytes, pos: int, elem: _PlyElement, endian: str) -> np.dtype | None:
    """Record dtype of an element with lists when every row has the first row's list lengths, else ``None``."""
    fields, lengths, p = [], [], pos
    for j, prop in enumerate(elem.props):
        if prop.count_dtype is None:
            fields.append((f"p{j}", endian + prop.dtype))
            p += np.dtype(prop.dtype).itemsize
            continue
        size = np.dtype(prop.count_dtype).itemsize
        if p + size > len(data):
            return None
        (k,) = struct.unpack_from(endian + _STRUCT_CHARS[prop.count_dtype], data, p)
        if k < 0 or p + size + k * np.dtype(prop.dtype).itemsize > len(data):
            return None
        fields += [(f"c{j}", endian + prop.count_dtype), (f"l{j}", endian + prop.dtype, (k,))]
        lengths.append((f"c{j}", k))
        p += size + k * np.dtype(prop.dtype).itemsize
    record = np.dtype(fields)
    if elem.count == 0 or pos + elem.count * record.itemsize > len(data):
        return None
    rec = np.frombuffer(data, dtype=record, count=elem.count, offset=pos)
    return record if all((rec[c] == k).all() for c, k in lengths) else None


def _ply_binary_rows(path, data: bytes, pos: int, elem: _PlyElement, endian: str, collect: bool):
    """Walk an element with list properties row by row (each row consumes >= 1 byte)."""
    values: list[float] = []
    n = len(data)
    truncated = f"truncated binary data in element {elem.name!r}"
    for _ in range(elem.count if elem.props else 0):
        for prop in elem.props:
            kind = prop.count_dtype or prop.dtype
            size = np.dtype(kind).itemsize
            if pos + size > n:
                raise _err(path, truncated)
            (value,) = struct.unpack_from(endian + _STRUCT_CHARS[kind], data, pos)
            pos += size
            if prop.count_dtype is None:
                values.append(value)
            elif value < 0:
                raise _err(path, f"element {elem.name!r}: negative list length {value}")
            else:
                pos += value * np.dtype(prop.dtype).itemsize
    if pos > n:
        raise _err(path, truncated)
    return pos, _scalar_columns(path, values, elem, f"element {elem.name!r}") if collect else []


# ---------------------------------------------------------------------------------------- OFF

_OFF_HEADER = re.compile(r"^(ST)?(C)?(N)?OFF(.*)$")


def read_off(path: PathLike, n_samples: int | None = None, seed: int = 0) -> np.ndarray:
    """Read an ASCII ``.off`` mesh: its vertices, or points sampled uniformly on its surface.

    Polygons are triangulated as fans; samples pick a triangle with probability proportional
    to its area and a uniform point inside it, using ``np.random.default_rng(seed)``.

    Args:
        n_samples: number of surface samples; ``None`` (or a mesh without faces) returns the vertices.
        seed: sampling seed (same seed, same points).

    Returns:
        ``float32`` array ``[n_samples, 3]``, or the vertices ``[V, 3]`` (``[V, 6]`` for ``NOFF``
        files, whose vertices carry normals).
    """
    _check_n_samples(n_samples)
    lines = _text_lines(_decode(path, _read_bytes(path)), inline_comments=True)
    verts, normals, tris = _off_parse(path, lines)
    if n_samples is None or len(tris) == 0:
        return _finish(path, verts, normals)
    _finish(path, verts)  # reject non-finite vertices before sampling
    return _finish(path, _sample_triangles(path, verts, tris, int(n_samples), seed))


def _off_parse(path: PathLike, lines: list[tuple[int, str]]):
    """Vertices float64 ``[V, 3]``, normals ``[V, 3]`` or ``None``, triangles int64 ``[T, 3]``."""
    match = _OFF_HEADER.match(lines[0][1]) if lines else None
    if not match:
        raise _err(path, "malformed OFF header: the first line must be 'OFF'")
    rest, body = match.group(4).strip(), lines[1:]
    if not rest:
        if not body:
            raise _err(path, "malformed OFF header: no vertex/face counts")
        rest, body = body[0][1], body[1:]
    counts = rest.split()
    if len(counts) < 2 or len(counts) > 3 or not all(c.isdigit() for c in counts):
        raise _err(path, f"malformed OFF header: expected 'n_vertices n_faces [n_edges]', got {rest[:40]!r}")
    nv, nf = int(counts[0]), int(counts[1])
    if nv == 0:
        raise _err(path, "contains no points (0 vertices)")
    if len(body) < nv + nf:
        raise _err(path, f"truncated OFF data: expected {nv} vertex + {nf} face lines, got {len(body)}")
    if len(body) > nv + nf:
        raise _err(path, f"more data than the header declares: {len(body)} lines after the counts, "
                         f"the header declares {nv} vertices + {nf} faces")
    width = 6 if match.group(3) else 3
    table = _rows_to_array(path, body[:nv], width, exact=False)
    normals = table[:, 3:6] if width == 6 else None
    return table[:, :3], normals, _off_faces(path, body[nv : nv + nf], nv)


def _off_faces(path: PathLike, lines: list[tuple[int, str]], nv: int) -> np.ndarray:
    """Fan-triangulate face lines ``k i_1 ... i_k [colour]`` into int64 ``[T, 3]``; check indices."""
    tris: list[tuple[int, int, int]] = []
    for no, line in lines:
        toks = line.split()
        try:
            k = int(toks[0])
            idx = [int(t) for t in toks[1 : 1 + k]]
        except ValueError:
            raise _err(path, f"line {no}: malformed face {line[:40]!r}") from None
        if k < 3 or len(idx) < k:
            raise _err(path, f"line {no}: a face needs at least 3 vertex indices, got {line[:40]!r}")
        if min(idx) < 0 or max(idx) >= nv:
            bad = next(i for i in idx if i < 0 or i >= nv)
            raise _err(path, f"line {no}: face references vertex {bad}, but there are only {nv} vertices")
        tris.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, k - 1))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _sample_triangles(path: PathLike, verts: np.ndarray, tris: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` points float64 ``[n, 3]`` uniform on the triangles ``tris [T, 3]`` of ``verts [V, 3]``."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 0:
        raise _err(path, "mesh has zero surface area: cannot sample points on it")
    rng = np.random.default_rng(seed)
    pick = np.searchsorted(np.cumsum(areas), rng.random(n) * total, side="right")
    pick = np.minimum(pick, len(tris) - 1)
    u, v = rng.random((2, n, 1))
    su = np.sqrt(u)
    return (1 - su) * a[pick] + su * (1 - v) * b[pick] + su * v * c[pick]


# ---------------------------------------------------------------------------------------- NPY


def read_npy(path: PathLike, columns: Columns = None) -> np.ndarray:
    """Read a ``.npy`` numeric array ``[N, C]``, ``C >= 3`` (loaded with ``allow_pickle=False``).

    Args:
        columns: what the ``C`` columns hold (:func:`parse_columns`); ``None``: x, y, z first,
            further columns not read.

    Returns:
        ``float32`` array ``[N, 3]``, or ``[N, 6]`` when ``columns`` names normals.
    """
    data = _read_bytes(path)
    _npy_check_header(path, data)
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # corrupt headers raise assorted errors inside numpy
        raise _err(path, f"cannot load as .npy: {e}") from None
    if arr.dtype.kind not in "fiu":
        raise _err(path, f"unsupported dtype {arr.dtype} (need a numeric array)")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _err(path, f"expected an array of shape [N, C] with C >= 3, got shape {list(arr.shape)}")
    xyz, normals = _headerless(path, arr.shape[1], parse_columns(columns))
    return _finish(path, arr[:, xyz], arr[:, normals] if normals else None)


def _npy_check_header(path: PathLike, data: bytes) -> None:
    """Reject non-.npy data, object dtypes and truncated data before ``np.load`` allocates anything."""
    if data.startswith(b"PK"):
        raise _err(path, "not a single .npy array (an .npz archive?)")
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
        if version not in read:
            return  # newer versions: left to np.load
        shape, _, dtype = read[version](f)
    except Exception as e:  # assorted errors for corrupt headers
        raise _err(path, f"malformed .npy header: {e}") from None
    if dtype.hasobject:
        raise _err(path, f"unsupported dtype {dtype} (object arrays are not loaded)")
    need, got = int(np.prod(shape, dtype=object)) * dtype.itemsize, len(data) - f.tell()
    if got < need:
        raise _err(path, f"truncated .npy data: expected {need} bytes, got {got}")
    _reject_extra(path, data[f.tell() + need :], f"{got} bytes of data", f"shape {list(shape)}, {need} bytes")


# --------------------------------------------------------------------------------------- text


_NAME = re.compile(r"[A-Za-z_][\w.]*")


def read_txt(path: PathLike, columns: Columns = None) -> np.ndarray:
    """Read a text point file (``.txt``/``.xyz``/``.pts``/``.csv``): one point per row, ``>= 3`` columns.

    Values are separated by whitespace or commas. Blank lines and lines starting with ``#`` are
    skipped. The first row may be a single integer point count (checked against the rows) or a
    row of column names (then ``x y z`` and ``nx ny nz``/``normal_x ...`` are picked by name).

    Args:
        columns: what the columns of a file without a name row hold (:func:`parse_columns`);
            ``None``: x, y, z first, further columns not read. A name row takes precedence.

    Returns:
        ``float32`` array ``[N, 3]``, or ``[N, 6]`` when the name row or ``columns`` names normals.
    """
    lines = _text_lines(_decode(path, _read_bytes(path)))
    declared, names = None, None
    first = _split(lines[0][1]) if lines else []
    if len(first) == 1 and first[0].isdigit():
        declared, lines = int(first[0]), lines[1:]
    elif not all(map(_is_float, first)) and all(_NAME.fullmatch(t) for t in first):
        names, lines = first, lines[1:]
    if not lines:
        raise _err(path, "contains no points")
    width = len(names) if names else len(_split(lines[0][1]))
    if width < 3:
        raise _err(path, f"line {lines[0][0]}: expected at least 3 values (x y z), got {width}")
    table = _rows_to_array(path, lines, width)
    if declared is not None and declared != len(table):
        raise _err(path, f"the count line says {declared} points, but the file has {len(table)}")
    if names:
        xyz, normals = _select(path, names, "column")
    else:
        xyz, normals = _headerless(path, width, parse_columns(columns))
    return _finish(path, table[:, xyz], table[:, normals] if normals else None)


# ------------------------------------------------------------------------------------ writers


def _points_for_writing(points) -> np.ndarray:
    """``points`` as float32 ``[N, 3 or 6]`` with N >= 1 and finite values, else ``ValueError``."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 6) or pts.shape[0] == 0 or pts.dtype.kind not in "fiu":
        got = f"{pts.dtype} {list(pts.shape)}"
        raise ValueError(f"points must be a numeric array of shape [N, 3] or [N, 6], N >= 1; got {got}")
    pts = pts.astype("<f4")
    if not np.isfinite(pts).all():
        raise ValueError("points hold NaN or infinite values (or values beyond float32 range)")
    return pts


def _ascii_rows(pts: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savetxt(buf, pts, fmt="%.9g")  # 9 significant digits round-trip float32 exactly
    return buf.getvalue()


def write_pcd(path: PathLike, points, binary: bool = True) -> Path:
    """Write ``points`` (``[N, 3]`` xyz or ``[N, 6]`` xyz + normals, any real dtype) as PCD v0.7.

    Fields ``x y z [normal_x normal_y normal_z]``, float32; ``DATA binary`` or ``ascii``.
    Returns the path written.
    """
    pts = _points_for_writing(points)
    n, c = pts.shape
    names = "x y z" + (" normal_x normal_y normal_z" if c == 6 else "")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {names}\nSIZE {' '.join(['4'] * c)}\nTYPE {' '.join(['F'] * c)}\n"
        f"COUNT {' '.join(['1'] * c)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    out = Path(path)
    out.write_bytes(header.encode("ascii") + (pts.tobytes() if binary else _ascii_rows(pts)))
    return out


def write_ply(path: PathLike, points, binary: bool = True) -> Path:
    """Write ``points`` (``[N, 3]`` xyz or ``[N, 6]`` xyz + normals, any real dtype) as a PLY vertex list.

    Properties ``float x y z [nx ny nz]``; ``binary_little_endian`` or ``ascii``. Returns the path written.
    """
    pts = _points_for_writing(points)
    n, c = pts.shape
    props = "".join(f"property float {name}\n" for name in ["x", "y", "z", "nx", "ny", "nz"][:c])
    fmt = "binary_little_endian" if binary else "ascii"
    header = f"ply\nformat {fmt} 1.0\ncomment written by pointenet\nelement vertex {n}\n{props}end_header\n"
    out = Path(path)
    out.write_bytes(header.encode("ascii") + (pts.tobytes() if binary else _ascii_rows(pts)))
    return out
