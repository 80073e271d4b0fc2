"""Tests for the pure-pytree ring buffer."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsrl_jax.buffer import (
    BufferState,
    Transition,
    buffer_add,
    buffer_add_batch,
    buffer_init,
    buffer_sample,
)

O, N, M = 3, 2, 2


def make_transition(i) -> Transition:
    """A transition whose every field encodes the integer id i."""
    i = jnp.asarray(i, jnp.float32)
    return Transition(
        obs=jnp.full((O,), i),
        x=jnp.full((N,), i),
        action=jnp.full((M,), i),
        action_rect=jnp.full((M,), -i),
        reward=i,
        next_obs=jnp.full((O,), i + 1),
        next_x=jnp.full((N,), i + 1),
        done=jnp.zeros(()),
        omega0=jnp.full((N,), 0.5 * i),
    )


def make_transition_np(i) -> Transition:
    """Numpy twin of `make_transition` (cheap: no eager JAX dispatch)."""
    f = np.float32(i)
    full = np.full
    return Transition(
        full((O,), f), full((N,), f), full((M,), f), full((M,), -f), f,
        full((O,), f + 1), full((N,), f + 1), np.float32(0), full((N,), f / 2),
    )  # fmt: skip


def make_batch(ids) -> Transition:
    return jax.vmap(make_transition)(jnp.asarray(ids, jnp.float32))


EXAMPLE = make_transition(0)


def test_init_shapes_and_dtypes():
    s = buffer_init(EXAMPLE, 7)
    assert s.capacity == 7
    for leaf, ex in zip(s.data, EXAMPLE, strict=True):
        chex.assert_shape(leaf, (7, *jnp.shape(ex)))
        assert leaf.dtype == jnp.asarray(ex).dtype
    assert s.size.dtype == jnp.int32 and s.insert_pos.dtype == jnp.int32
    assert int(s.size) == 0 and int(s.insert_pos) == 0


@pytest.mark.parametrize("transform", [jax.jit, lambda f: f])
def test_ring_overwrite_order(transform):
    add = transform(buffer_add)
    s = buffer_init(EXAMPLE, 4)
    for i in range(6):
        s = add(s, make_transition(i))
    # Entries 0, 1 were overwritten by 4, 5 in place; 2, 3 remain.
    np.testing.assert_array_equal(s.data.reward, [4, 5, 2, 3])
    np.testing.assert_array_equal(s.data.action_rect[:, 0], [-4, -5, -2, -3])
    assert int(s.size) == 4 and int(s.insert_pos) == 2


@pytest.mark.parametrize("capacity,start,t", [(5, 0, 3), (5, 3, 4), (4, 1, 11), (3, 2, 3)])
def test_add_batch_equals_sequential(capacity, start, t):
    s = buffer_init(EXAMPLE, capacity)
    for i in range(start):
        s = buffer_add(s, make_transition(100 + i))
    seq = s
    for i in range(t):
        seq = buffer_add(seq, make_transition(i))
    bat = jax.jit(buffer_add_batch)(s, make_batch(range(t)))
    chex.assert_trees_all_equal(seq, bat)


def test_add_batch_empty_is_noop():
    s = buffer_add(buffer_init(EXAMPLE, 3), make_transition(1))
    chex.assert_trees_all_equal(buffer_add_batch(s, make_batch([])), s)


_add_jit = jax.jit(buffer_add)
_sample_jit = jax.jit(buffer_sample, static_argnums=2)


@settings(max_examples=30, deadline=None)
@given(
    capacity=st.sampled_from([1, 4, 7]),
    n_added=st.integers(1, 15),
    seed=st.integers(0, 2**31 - 1),
)
def test_sample_only_filled_entries(capacity, n_added, seed):
    s = buffer_init(EXAMPLE, capacity)
    # Ids start at 1, so an unfilled (zero) slot would be detectable.
    for i in range(1, n_added + 1):
        s = _add_jit(s, make_transition_np(i))
    batch = _sample_jit(s, jax.random.PRNGKey(seed), 64)
    assert int(s.size) == min(n_added, capacity)
    stored = set(np.asarray(s.data.reward[: int(s.size)]).tolist())
    assert 0 not in stored
    assert set(np.asarray(batch.reward).tolist()) <= stored
    # Every field comes from the same stored transition.
    np.testing.assert_array_equal(batch.obs[:, 0], batch.reward)
    np.testing.assert_array_equal(batch.next_x[:, 0], batch.reward + 1)


def test_sample_shapes_and_uniform():
    s = buffer_add_batch(buffer_init(EXAMPLE, 8), make_batch(range(1, 6)))
    batch = jax.jit(buffer_sample, static_argnums=2)(s, jax.random.PRNGKey(0), 5000)
    chex.assert_shape(batch.obs, (5000, O))
    chex.assert_shape(batch.reward, (5000,))
    counts = np.bincount(np.asarray(batch.reward, int), minlength=6)[1:]
    np.testing.assert_allclose(counts / 5000, 0.2, atol=0.03)


def test_vmap_batch_of_buffers():
    caps, b = 4, 3
    states = jax.vmap(lambda _: buffer_init(EXAMPLE, caps))(jnp.arange(b))
    ids = jnp.arange(b * 6, dtype=jnp.float32).reshape(b, 6)
    states = jax.vmap(buffer_add_batch)(states, jax.vmap(make_batch)(ids))
    states = jax.vmap(buffer_add)(states, jax.vmap(make_transition)(jnp.array([50.0, 60, 70])))
    keys = jax.random.split(jax.random.PRNGKey(1), b)
    samples = jax.vmap(buffer_sample, in_axes=(0, 0, None))(states, keys, 16)
    chex.assert_shape(samples.obs, (b, 16, O))
    for k in range(b):
        single = buffer_init(EXAMPLE, caps)
        single = buffer_add_batch(single, make_batch(ids[k]))
        single = buffer_add(single, make_transition(jnp.array([50.0, 60, 70])[k]))
        chex.assert_trees_all_equal(jax.tree.map(lambda v, k=k: v[k], states), single)
        # Buffers are independent: samples of buffer k come from buffer k only.
        assert set(np.asarray(samples.reward[k]).tolist()) <= set(
            np.asarray(single.data.reward).tolist()
        )


def test_bad_capacity():
    for cap in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="capacity"):
            buffer_init(EXAMPLE, cap)
    with pytest.raises(TypeError, match="Transition"):
        buffer_init({"obs": jnp.zeros(3)}, 4)


def test_bad_transition_shapes():
    s = buffer_init(EXAMPLE, 4)
    with pytest.raises(ValueError, match="Transition.obs has shape"):
        buffer_add(s, EXAMPLE._replace(obs=jnp.zeros(O + 1)))
    with pytest.raises(ValueError, match="Transition.reward has shape"):
        buffer_add(s, EXAMPLE._replace(reward=jnp.zeros(1)))
    with pytest.raises(ValueError, match="structure"):
        buffer_add(s, EXAMPLE._replace(omega0=(jnp.zeros(N), jnp.zeros(N))))
    with pytest.raises(TypeError, match="Transition"):
        buffer_add(s, tuple(EXAMPLE))
    with pytest.raises(ValueError, match="shape"):
        buffer_add_batch(s, EXAMPLE)  # unbatched input to the batch add
    with pytest.raises(ValueError, match="batch_size"):
        buffer_sample(s, jax.random.PRNGKey(0), 0)


def test_no_retrace_across_adds():
    add = jax.jit(chex.assert_max_traces(buffer_add, n=1))
    s = buffer_init(EXAMPLE, 3)
    for i in range(5):
        s = add(s, make_transition(i))
    assert isinstance(s, BufferState)
