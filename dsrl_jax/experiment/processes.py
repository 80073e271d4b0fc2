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


def _lost(exc: Exception) -> bool:
    """Whether ``exc`` is a collective's transport failing: jax's runtime error,
    or the ValueError in which jax 0.9 wraps gloo's (``Gloo AllGather failed``)."""
    return isinstance(exc, jax.errors.JaxRuntimeError) or (
        isinstance(exc, ValueError) and "Gloo" in str(exc))


def _collective(fn):
    """Turn a failed collective into ``ProcessLost``; any other error passes."""

    @functools.wraps(fn)
    def wrapped(*args):
        if count() == 1:
            return fn(*args)
        try:
            return fn(*args)
        except Exception as exc:
            if not _lost(exc):
                raise
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ProcessLost(f"a process of this run stopped or cannot be reached ({first})") \
                from exc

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


def main_decides(flag: bool) -> bool:
    """The main process's ``flag``, on every process."""
    return bool(main_value(np.asarray(flag, np.bool_)))


@_collective
def every(flag: bool) -> bool:
    """Whether ``flag`` holds on every process (each passes its own)."""
    if count() == 1:
        return bool(flag)
    return bool(np.all(np.asarray(multihost_utils.process_allgather(np.asarray(flag)))))


def put_sharded(tree, sharding):
    """``tree`` (the same host value on every process) placed with ``sharding``;
    across processes each one keeps only its own devices' shards."""
    if count() == 1:
        return jax.device_put(tree, sharding)
    host = jax.device_get(tree)
    return jax.tree.map(
        lambda x: jax.make_array_from_callback(np.shape(x), sharding, lambda idx: x[idx]), host)


@_collective
def _main_bytes(data: np.ndarray) -> np.ndarray:
    # broadcast_one_to_all sums the main's array with zeros from the others; on
    # raw bytes that sum is exact (a float sum turns -0.0 into 0.0 and a 64-bit
    # array, under 32-bit JAX, into a 32-bit one).
    return np.asarray(multihost_utils.broadcast_one_to_all(data), np.uint8)


def main_value(tree):
    """The main process's value of ``tree`` (numpy arrays of the same shapes
    and dtypes on every process), on every process, bit for bit."""
    if count() == 1:
        return tree

    def one(x):
        x = np.asarray(x)
        flat = np.ascontiguousarray(x).reshape(-1)  # (ascontiguousarray makes 0-d arrays 1-d)
        return _main_bytes(flat.view(np.uint8)).view(x.dtype).reshape(x.shape)

    return jax.tree.map(one, tree)


def main_text(text: str) -> str:
    """The main process's ``text``, on every process."""
    if count() == 1:
        return text
    data = np.frombuffer(text.encode(), np.uint8)
    size = int(main_value(np.asarray(data.size, np.int32)))
    mine = data if is_main() else np.zeros(size, np.uint8)  # the others only send zeros
    return bytes(main_value(mine)).decode()
