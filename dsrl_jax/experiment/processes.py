"""One training across several JAX processes (``jax.distributed``, CPU collectives).

Every process runs the same host loop (``runner.run``) on the same config; the
seed axis of the training state is sharded over the devices of all processes,
so each process computes its own block of seeds and no seed is computed
twice. Seeds never interact, so the compiled chunk holds no collective; the
host loop gathers what it writes (metrics, the policy, checkpoints) with
``multihost_utils``, and only the main process (index 0) writes the run
folder. Collectives need every process to take part in the same order, so
every decision between chunks (save a checkpoint or not) is the main
process's, broadcast to the others.

With one process every function here is the single-process operation
(``jax.device_get``, no barrier), so the runner has one code path.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
from jax.experimental import multihost_utils


class ProcessLost(RuntimeError):
    """A collective failed: another process of the run stopped or is unreachable."""


def _collective(fn):
    """Turn a failed collective (gloo reports a peer's reset connection as a
    ValueError, the coordination service others) into ``ProcessLost``."""

    @functools.wraps(fn)
    def wrapped(*args):
        if count() == 1:
            return fn(*args)
        try:
            return fn(*args)
        except Exception as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ProcessLost(f"a process of this run stopped or cannot be reached ({first})") \
                from None

    return wrapped


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a training of ``num_processes`` processes (call before any JAX
    computation). The CPU backend's collectives are gloo's."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def count() -> int:
    return jax.process_count()


def index() -> int:
    return jax.process_index()


def is_main() -> bool:
    """Whether this process writes the run folder (process 0)."""
    return jax.process_index() == 0


@_collective
def to_host(tree):
    """``tree``'s global value as numpy arrays, on every process."""
    if count() == 1:
        return jax.device_get(tree)
    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


@_collective
def main_decides(flag: bool) -> bool:
    """The main process's ``flag``, on every process."""
    if count() == 1:
        return bool(flag)
    return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag, np.bool_)))


@_collective
def barrier(name: str) -> None:
    """Wait until every process reached the barrier called ``name``."""
    if count() > 1:
        multihost_utils.sync_global_devices(name)


@_collective
def put_sharded(tree, sharding):
    """``tree`` (the same host value on every process) placed with ``sharding``;
    across processes each one keeps only its own devices' shards."""
    if count() == 1:
        return jax.device_put(tree, sharding)
    host = jax.device_get(tree)
    return jax.tree.map(
        lambda x: jax.make_array_from_callback(np.shape(x), sharding, lambda idx: x[idx]), host)


@_collective
def main_value(tree):
    """The main process's value of ``tree`` (numpy arrays of the same shapes
    on every process), on every process."""
    if count() == 1:
        return tree
    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree))


def main_text(text: str) -> str:
    """The main process's ``text``, on every process."""
    if count() == 1:
        return text
    data = np.frombuffer(text.encode(), np.uint8)
    size = int(main_value(np.asarray(data.size, np.int64)))
    padded = np.zeros(size, np.uint8)
    padded[:min(size, data.size)] = data[:size]
    return bytes(main_value(padded)).decode()
