"""Compiled training chunks kept on disk, so a rerun of a config neither traces nor compiles.

XLA's persistent cache (``xla_cache``) saves the compile of a chunk, but JAX still
traces and lowers the Python program to find its cache key: about 3 s of quad's
default dsrl chunk, most of a warm start. This module stores the compiled
executable itself (``jax.experimental.serialize_executable``) in a subfolder of
that cache, under a key of everything the program is made from: the config,
the shapes and dtypes of the training state, the chunk's length, the source of
this package, the jax and jaxlib versions, the processor and ``XLA_FLAGS``. A
matching key loads the executable; anything else is a miss, and the runner
traces and compiles as usual and stores the result. A loaded executable is the
stored one, so its numbers are the same.

The command line turns it on (``enable``) with the XLA cache, so both follow
``DSRL_JAX_CACHE``; the library never stores anything by itself. It covers only
the package's own envs (``covers``): the key digests this package's source, not
the module of an env defined elsewhere, whose edits it could not see; and only a
run on one device in one process, whose executables carry no sharding.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
from pathlib import Path

import jax
import jaxlib

from dsrl_jax.experiment import machine, processes

SUBFOLDER = "dsrl_jax_chunks"
# The newest files kept (a default chunk is a few MB); older ones are removed on a store.
MAX_FILES = 64


_enabled = False


def enable() -> bool:
    """Store and load chunks from now on, in the XLA cache's folder (a no-op
    without one: storing needs the folder). Returns whether it is on."""
    global _enabled
    _enabled = bool(jax.config.jax_compilation_cache_dir)
    return _enabled


def covers(env) -> bool:
    """Whether a run of ``env`` may be stored: an env class of this package."""
    return type(env).__module__.startswith("dsrl_jax.")


@functools.cache
def source_digest() -> str:
    """A digest of every Python file of this package: a code change is a new program."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def folder() -> Path | None:
    """Where chunks are stored, or None when storing is off."""
    base = jax.config.jax_compilation_cache_dir
    if not (_enabled and base) or jax.device_count() != 1 or processes.count() != 1:
        return None
    return Path(base) / SUBFOLDER


def key(config_json: str, state, length: int) -> str:
    """The chunk's name: a digest of everything its program is built from."""
    shapes = [(str(leaf.dtype), tuple(leaf.shape)) for leaf in jax.tree.leaves(state)]
    parts = {"config": config_json, "state": repr(shapes),
             "structure": str(jax.tree.structure(state)), "length": int(length),
             "source": source_digest(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
             "cpu": machine.cpu_key(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
             "backend": jax.default_backend(), "x64": bool(jax.config.jax_enable_x64)}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def load(name: str):
    """The stored executable ``name``, or None (absent, unreadable, or from
    another runtime that cannot load it)."""
    where = folder()
    path = None if where is None else where / f"{name}.bin"
    if path is None or not path.is_file():
        return None
    from jax.experimental import serialize_executable

    try:
        payload, in_tree, out_tree = pickle.loads(path.read_bytes())
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # a corrupt or foreign file is a miss; the chunk compiles
        return None


def store(name: str, compiled) -> bool:
    """Writes ``compiled`` as ``name`` (atomically); False when off or not
    serialisable. Keeps the ``MAX_FILES`` newest files."""
    where = folder()
    if where is None:
        return False
    from jax.experimental import serialize_executable

    try:
        blob = pickle.dumps(serialize_executable.serialize(compiled))
        where.mkdir(parents=True, exist_ok=True)
        tmp = where / f"{name}.{os.getpid()}.tmp"
        tmp.write_bytes(blob)
        tmp.replace(where / f"{name}.bin")
    except (OSError, ValueError, TypeError, pickle.PicklingError):
        return False
    stored = sorted(where.glob("*.bin"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in stored[MAX_FILES:]:
        old.unlink(missing_ok=True)
    return True
