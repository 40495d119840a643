"""Process-level tuning for CPU runs."""

from __future__ import annotations

import ctypes
import os
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def tune_allocator() -> bool:
    """Keep freed memory in the process instead of handing it back to the OS (glibc ``mallopt``).

    PyTorch's CPU allocator gets every large tensor from ``malloc``, which glibc serves with a fresh
    ``mmap`` above 32 MiB: each new activation then pays a page fault per 4 KiB on first touch,
    which costs more than the arithmetic in a training step of these networks. Called by the
    ``pointenet`` command (not on import); set ``POINTENET_NO_MALLOPT=1`` to skip. Returns whether
    the setting was applied.
    """
    if os.environ.get("POINTENET_NO_MALLOPT") or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 1 << 40))
    except (OSError, AttributeError):
        return False
