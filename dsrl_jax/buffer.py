"""Pure-pytree ring replay buffer.

The buffer is a `BufferState` (a flax struct dataclass) holding one
`Transition` of arrays whose leading axis is the (static) capacity. All
functions are pure, so they jit, scan and vmap: vmapping over seeds gives a
batch of independent buffers, one per learner.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class Transition(NamedTuple):
    """One environment step, as stored in the buffer.

    Attributes:
        obs: Observation s, shape (o,).
        x: Physical state (the shield needs it), shape (n,).
        action: The policy's noisy action a, shape (m,).
        action_rect: The shield's output a_R (what was executed), shape (m,).
        reward: Scalar reward, shape ().
        next_obs: Next observation s', shape (o,).
        next_x: Next physical state, shape (n,).
        done: 1.0 if s' is terminal else 0.0, shape ().
        omega0: The episode's disturbance sample, shape (n,).
    """

    obs: jax.Array
    x: jax.Array
    action: jax.Array
    action_rect: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    next_x: jax.Array
    done: jax.Array
    omega0: jax.Array


@struct.dataclass
class BufferState:
    """Ring buffer contents.

    Attributes:
        data: A `Transition` of arrays with leading axis = capacity.
        insert_pos: Index the next transition is written to (int32).
        size: Number of filled entries, at most capacity (int32).
    """

    data: Transition
    insert_pos: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        """Static capacity (length of the leading axis)."""
        return jax.tree.leaves(self.data)[0].shape[0]


def buffer_init(example: Transition, capacity: int) -> BufferState:
    """Creates an empty buffer shaped after one example transition.

    Args:
        example: A single (unbatched) transition; only shapes/dtypes are used.
        capacity: Number of transitions held; a positive Python int.

    Returns:
        An empty `BufferState` (zeros, `insert_pos = size = 0`).

    Raises:
        ValueError: If capacity is not a positive int.
        TypeError: If example is not a `Transition`.
    """
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity <= 0:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    if not isinstance(example, Transition):
        raise TypeError(f"example must be a Transition, got {type(example).__name__}")

    def zeros(leaf):
        leaf = jnp.asarray(leaf)
        return jnp.zeros((capacity, *leaf.shape), leaf.dtype)

    return BufferState(
        data=jax.tree.map(zeros, example),
        insert_pos=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def _check_and_cast(state: BufferState, transitions: Transition, lead: tuple[int, ...]):
    """Checks structure/shapes against the buffer, casts to its dtypes.

    Shapes are static, so this runs at trace time and costs nothing in jit.
    `lead` is the expected extra leading shape: () for one transition, (T,)
    for a batch (T is read from the input).
    """
    if not isinstance(transitions, Transition):
        raise TypeError(f"expected a Transition, got {type(transitions).__name__}")
    want = jax.tree.structure(state.data)
    got = jax.tree.structure(transitions)
    if want != got:
        raise ValueError(f"transition structure {got} differs from the buffer's {want}")
    out = []
    for name, buf, new in zip(Transition._fields, state.data, transitions, strict=True):
        new = jnp.asarray(new)
        expected = (*lead, *buf.shape[1:])
        if new.shape != expected:
            raise ValueError(
                f"Transition.{name} has shape {new.shape}, expected {expected} "
                "(the example's shape given to buffer_init)"
            )
        out.append(new.astype(buf.dtype))
    return Transition(*out)


def buffer_add(state: BufferState, transition: Transition) -> BufferState:
    """Adds one transition, overwriting the oldest entry when full.

    Args:
        state: The buffer.
        transition: One unbatched transition with the example's shapes.

    Returns:
        The updated buffer.
    """
    t = _check_and_cast(state, transition, ())
    cap = state.capacity
    pos = state.insert_pos
    data = jax.tree.map(lambda d, v: d.at[pos].set(v), state.data, t)
    return state.replace(
        data=data,
        insert_pos=(pos + 1) % cap,
        size=jnp.minimum(state.size + 1, cap).astype(jnp.int32),
    )


def buffer_add_batch(state: BufferState, transitions: Transition) -> BufferState:
    """Adds T transitions (leading axis T), equal to T sequential `buffer_add`s.

    When T exceeds the capacity only the last `capacity` transitions survive,
    so only those are written: this keeps scatter indices unique (duplicate
    indices in a scatter have no defined winner).

    Args:
        state: The buffer.
        transitions: A `Transition` whose leaves have leading axis T.

    Returns:
        The updated buffer.
    """
    if not isinstance(transitions, Transition):
        raise TypeError(f"expected a Transition, got {type(transitions).__name__}")
    first = jnp.asarray(transitions.obs)
    if first.ndim == 0:
        raise ValueError("buffer_add_batch needs a leading time axis on every field")
    n = first.shape[0]
    t = _check_and_cast(state, transitions, (n,))
    cap = state.capacity
    keep = min(n, cap)
    skip = n - keep
    t = jax.tree.map(lambda v: v[skip:], t)
    idx = (state.insert_pos + skip + jnp.arange(keep, dtype=jnp.int32)) % cap
    data = jax.tree.map(lambda d, v: d.at[idx].set(v), state.data, t)
    return state.replace(
        data=data,
        insert_pos=((state.insert_pos + n) % cap).astype(jnp.int32),
        size=jnp.minimum(state.size + n, cap).astype(jnp.int32),
    )


def buffer_sample(state: BufferState, key: jax.Array, batch_size: int) -> Transition:
    """Samples uniformly, with replacement, from the filled part.

    Valid when `state.size >= 1`; on an empty buffer it returns entry 0
    (zeros) rather than failing, since the size is traced.

    Args:
        state: The buffer.
        key: PRNG key.
        batch_size: Static number of transitions to draw (>= 1).

    Returns:
        A `Transition` whose leaves have leading axis `batch_size`.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    # Filled entries are always indices [0, size): writes start at 0 and the
    # ring only wraps once size == capacity.
    high = jnp.maximum(state.size, 1)
    idx = jax.random.randint(key, (batch_size,), 0, high)
    return jax.tree.map(lambda d: d[idx], state.data)
