"""Process-level settings: the device to run on, and the CPU allocator's tuning.

Imports nothing of the package (``torch`` only inside functions), so any layer may use it."""

from __future__ import annotations

import ctypes
import os
import platform
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_INT_MAX = 2**31 - 1  # mallopt takes a C int: a larger value must not wrap (1 << 40 wraps to 0)
_setting = {"allocator": "default"}


def select_device(name: str = "auto") -> torch.device:
    """The ``torch.device`` of ``train.device`` / ``--device``: ``auto`` (CUDA when available),
    ``cpu``, ``cuda`` or ``cuda:N``; ``ValueError`` when CUDA is asked for but absent."""
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"device {name!r} is not a device; use auto, cpu, cuda or cuda:N") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train.device={name!r} but CUDA is not available; use train.device=cpu")
    return device


def tune_allocator() -> bool:
    """Keep freed memory in the process instead of handing it back to the OS (glibc ``mallopt``).

    PyTorch's CPU allocator gets every large tensor from ``malloc``, which glibc serves with a fresh
    ``mmap`` above 32 MiB: each new activation then pays a page fault per 4 KiB on first touch
    (15-20 % of our CPU training step; about half of a forward pass that allocates a tensor per
    layer, as the authors' layout does). Here no block is
    ``mmap``-ed and the top of the heap is trimmed only past 2 GiB free (``M_TRIM_THRESHOLD``);
    a trim threshold of 0 would give every freed top block back and fault it in again.

    Called by the ``pointenet`` command (not on import); set ``POINTENET_NO_MALLOPT=1`` to skip.
    Returns whether the setting was applied.
    """
    if os.environ.get("POINTENET_NO_MALLOPT") or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _INT_MAX))
    if applied:
        _setting["allocator"] = "tuned"
    return applied


def allocator_setting() -> str:
    """This process's allocator, for benchmark reports: ``"tuned"`` once :func:`tune_allocator`
    has applied its setting (the ``pointenet`` command does), else ``"default"``."""
    return _setting["allocator"]


def cpu_description(cpuinfo: str | None = None) -> str:
    """The CPU a benchmark ran on, for its report: the model name (``/proc/cpuinfo`` on Linux,
    or the text given as ``cpuinfo``; else :func:`platform.processor`) and the vector
    instruction set PyTorch's kernels use, e.g. ``"AMD EPYC (AVX2)"``. Speed-up ratios depend
    on both (docs/performance.md: the same code gave 2.9x on an AVX-512 Intel CPU, 2.1x on this
    project's AVX2 AMD one)."""
    import torch

    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    name = ""
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            name = value.strip()
            break
    name = name or platform.processor() or platform.machine() or "unknown CPU"
    return f"{name} ({torch.backends.cpu.get_cpu_capability()})"
