"""Compiled training chunks kept on disk, so a rerun of a config neither traces nor compiles.

XLA's persistent cache (``xla_cache``) saves the compile of a chunk, but JAX still
traces and lowers the Python program to find its cache key, which for the default
configs is most of a warm start (``make bench-startup``). This module stores the
compiled executable itself (``jax.experimental.serialize_executable``) in a
subfolder of that cache, under a digest (``key``) of: the config, the dtypes,
shapes, weak types and tree structure of the training state, the chunk's length,
the source of this package, the versions of Python, jax, jaxlib, numpy, flax, optax,
chex and brax, JAX's configuration values (but its cache, logging and timeout
settings), the device kind and platform, the processor and ``XLA_FLAGS``. A
matching key loads the executable; anything else is a miss, and the runner traces
and compiles as usual and stores the result. A loaded executable is the stored one,
so its numbers are the same.

The command line turns it on (``enable``) with the XLA cache, so both follow
``DSRL_JAX_CACHE``, and so do ``compare --jobs``'s workers; the library never
stores anything by itself. It covers only
the package's own envs (``covers``): the key digests this package's source, not
the module of an env defined elsewhere, whose edits it could not see; and only a
run on one device in one process, whose executables carry no sharding.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import sys
import time
from pathlib import Path

import jax

from dsrl_jax.experiment import machine, processes

SUBFOLDER = "dsrl_jax_chunks"
# Distributions whose code is traced into a chunk.
LIBRARIES = ("jax", "jaxlib", "numpy", "flax", "optax", "chex", "brax")
# JAX settings that do not change a program: where and how it is cached, logged, waited for.
_IGNORED_SETTINGS = ("cache", "log", "timeout", "explain", "dump")
# The newest files kept (a default chunk is a few MB); older ones are removed on a store.
MAX_FILES = 64


_enabled = False


def enable() -> bool:
    """Store and load chunks from now on, in the XLA cache's folder (a no-op
    without one: storing needs the folder). Returns whether it is on."""
    global _enabled
    _enabled = bool(jax.config.jax_compilation_cache_dir)
    return _enabled


def is_enabled() -> bool:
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


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def _jax_settings() -> str:
    return repr(sorted((name, repr(value)) for name, value in jax.config.values.items()
                       if not any(word in name for word in _IGNORED_SETTINGS)))


def key(config_json: str, state, length: int) -> str:
    """The chunk's name: a digest of everything the module docstring lists."""
    leaves = [(str(leaf.dtype), tuple(leaf.shape), bool(getattr(leaf, "weak_type", False)))
              for leaf in jax.tree.leaves(state)]
    device = jax.devices()[0]
    parts = {"config": config_json, "state": repr(leaves),
             "structure": str(jax.tree.structure(state)), "length": int(length),
             "source": source_digest(), "python": sys.version,
             "libraries": {dist: _version(dist) for dist in LIBRARIES},
             "jax_settings": _jax_settings(), "device": device.device_kind,
             "platform": f"{device.platform} {device.client.platform_version}",
             "cpu": machine.cpu_key(), "xla_flags": os.environ.get("XLA_FLAGS", "")}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def compiled_chunk(config_json: str, env, state, length: int, build):
    """``(executable, loaded)``: the stored chunk of this program where there is one,
    else ``build()`` (trace and compile), stored for the next run. The key is
    computed only where storing is on for ``env``."""
    name = (key(config_json, state, length)
            if covers(env) and folder() is not None else None)
    stored = None if name is None else load(name)
    if stored is not None:
        return stored, True
    compiled = build()
    if name is not None:
        store(name, compiled)
    return compiled, False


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
        compiled = serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
        os.utime(path)  # pruning keeps the chunks used last
        return compiled
    except Exception:  # a corrupt or foreign file is a miss; the chunk compiles
        return None


def store(name: str, compiled) -> bool:
    """Writes ``compiled`` as ``name`` (atomically); False when off or when it
    cannot be written. Keeps the ``MAX_FILES`` chunks used last. Never raises:
    a chunk that compiled runs whether or not it could be stored."""
    where = folder()
    if where is None:
        return False
    from jax.experimental import serialize_executable

    tmp = where / f"{name}.{os.getpid()}.tmp"
    try:
        blob = pickle.dumps(serialize_executable.serialize(compiled))
        where.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(blob)
        tmp.replace(where / f"{name}.bin")
        _prune(where)
        return True
    except Exception:
        return False
    finally:
        tmp.unlink(missing_ok=True)


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:  # removed meanwhile by another run's pruning
        return 0.0


def _prune(where: Path) -> None:
    """The ``MAX_FILES`` chunks used last stay; temporary files of writers that
    died (older than an hour) go."""
    stored = sorted(where.glob("*.bin"), key=_mtime, reverse=True)
    for old in stored[MAX_FILES:]:
        old.unlink(missing_ok=True)
    for tmp in where.glob("*.tmp"):
        if time.time() - _mtime(tmp) > 3600:
            tmp.unlink(missing_ok=True)
