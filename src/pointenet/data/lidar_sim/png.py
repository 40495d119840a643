"""A minimal PNG encoder (zlib only): the black camera images of the simulated KITTI frames.

Its reader counterpart, :func:`pointenet.data.kitti.png_size`, parses the same signature and IHDR
header."""

from __future__ import annotations

import struct
import zlib

from ..kitti import PNG_SIGNATURE


def _chunk(kind: bytes, data: bytes) -> bytes:
    """One PNG chunk: length, type, data, CRC-32 of type and data."""
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def blank_png(height: int, width: int) -> bytes:
    """A valid black 8-bit grayscale PNG of ``height x width`` pixels, written with zlib."""
    raw = b"\x00" * ((width + 1) * height)  # filter byte 0 + one zero byte per pixel, per row
    return (PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(raw, 9)) + _chunk(b"IEND", b""))
