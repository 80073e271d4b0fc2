"""One line describing the machine, for benchmark and reproduction reports."""

from __future__ import annotations

import hashlib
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


def _cpuinfo() -> tuple[str | None, set[str]]:
    """The first processor's model name and feature flags (None, {} off Linux)."""
    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model is None:
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return model, flags


def cpu_key() -> str:
    """A short name for this processor's model and feature flags: XLA compiles
    CPU code for the features it finds, so executables are only shared
    between hosts with the same key."""
    model, flags = _cpuinfo()
    text = f"{model or platform.machine()}|{' '.join(sorted(flags))}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def describe() -> str:
    """``"<CPU model> (<vector ext>), <n> cores, Python <v>, jax <v> (<backend>)"``."""
    cpu = platform.processor() or platform.machine() or "unknown CPU"
    model, flags = _cpuinfo()
    cpu = model or cpu
    ext = vector_extension(flags)
    cpu = f"{cpu} ({ext})" if ext else cpu
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"jax {jax.__version__} ({jax.default_backend()})")
