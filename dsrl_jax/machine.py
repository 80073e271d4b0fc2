"""One line describing the machine, for benchmark and reproduction reports."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import jax


def describe() -> str:
    """``"<CPU model>, <n> cores, Python <v>, jax <v> (<backend>)"``."""
    cpu = platform.processor() or platform.machine() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"jax {jax.__version__} ({jax.default_backend()})")
