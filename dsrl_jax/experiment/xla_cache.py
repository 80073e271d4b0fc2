"""A persistent XLA compilation cache for the command line.

Compiling a training chunk is most of a short run's wall time (~30 s for a
default config on a 2-core CPU). JAX can store compiled executables on disk,
keyed by the program, the compile options and the jax/jaxlib versions, so a
second run of the same program loads it instead of compiling; the executable
is the same, and so are the numbers.

The command line uses it unless told not to (the library never changes
JAX's global configuration): in ``$DSRL_JAX_CACHE`` if that names a folder,
off if it is ``off`` (or ``0``, ``false``, ``no``: words a user means as off,
never taken as a folder's name), and otherwise in the user's cache folder
(``$XDG_CACHE_HOME`` or ``~/.cache``) under ``dsrl_jax/xla/<cpu key>``. A
cache JAX was already given through its own ``JAX_COMPILATION_CACHE_DIR`` is
left as it is. The default folder is one per processor model and feature
set (`machine.cpu_key`): XLA's CPU executables are compiled for the host's
instruction set, and jax 0.9's loader only warns (on stderr, a long line per
executable) when the features differ, so an executable from another CPU in a
shared home folder can die with SIGILL. A folder named in
``$DSRL_JAX_CACHE`` should be one per machine for the same reason.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from dsrl_jax.experiment import machine

ENV_VAR = "DSRL_JAX_CACHE"
OFF = ("off", "0", "false", "no")
# Oldest entries are evicted beyond this size (a default chunk is ~1 MB).
MAX_BYTES = 2 * 2**30


def default_folder(env=os.environ) -> Path:
    """The cache folder used when ``$DSRL_JAX_CACHE`` is unset."""
    base = Path(env["XDG_CACHE_HOME"]) if env.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "dsrl_jax" / "xla" / machine.cpu_key()


def enable(env=os.environ) -> Path | None:
    """Turns the cache on as the module docstring says; returns its folder
    (None when it is off)."""
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(env["JAX_COMPILATION_CACHE_DIR"])
    value = env.get(ENV_VAR, "")
    if value.strip().lower() in OFF:
        return None
    folder = Path(value) if value else default_folder(env)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:  # an unwritable home: run without the cache
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    # Worker processes (``compare --jobs``) read it from the environment.
    env["JAX_COMPILATION_CACHE_DIR"] = str(folder)
    return folder
