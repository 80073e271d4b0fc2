"""One line describing the machine, for benchmark and reproduction reports."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import jax


def vector_extension(flags: set[str]) -> str | None:
    """The widest x86 vector extension among /proc/cpuinfo ``flags``.

    Recorded because XLA's CPU kernels follow it: the same run on an AVX2 and
    an AVX-512 host rounds differently, and RL training amplifies that into
    other per-seed results (a run is bit-for-bit repeatable on one host only).
    """
    for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX")):
        if flag in flags:
            return name
    return None


def describe() -> str:
    """``"<CPU model> (<vector ext>), <n> cores, Python <v>, jax <v> (<backend>)"``."""
    cpu = platform.processor() or platform.machine() or "unknown CPU"
    model, flags = None, set()
    try:  # the first processor's entry
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model is None:
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    cpu = model or cpu
    ext = vector_extension(flags)
    cpu = f"{cpu} ({ext})" if ext else cpu
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"jax {jax.__version__} ({jax.default_backend()})")
