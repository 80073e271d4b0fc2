"""quad's single-nappe glide slope (``cone_nappes = 1``): the barrier, its
sampled-data margin, and what it forbids that the paper's double cone allows."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import envs, rows


def _states(rng, count, cot, z_low=-0.5, z_high=4.0):
    """States around the apex and up the cone, many near its surface and many
    within a step of the apex (where the margin's vertical term applies)."""
    z = np.concatenate([rng.uniform(z_low, z_high, count // 2),
                        rng.uniform(-0.05, 0.3, count - count // 2)])
    radius = np.abs(z) / cot * rng.uniform(0.0, 1.1, count)
    angle = rng.uniform(0, 2 * np.pi, count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)


def test_one_nappe_is_the_cone_above_the_apex_and_unsafe_below_it():
    two = envs.make("quad", cone_nappes=2)
    one = envs.make("quad")
    assert one.config.cone_nappes == 1  # the default: the ground below the apex is unsafe
    rng = np.random.default_rng(0)
    xs = jnp.asarray(_states(rng, 2000, 1.0), jnp.float32)
    h1 = np.asarray(jax.vmap(one.barriers)(xs))[:, 0]
    h2 = np.asarray(jax.vmap(two.barriers)(xs))[:, 0]
    above = np.asarray(xs[:, 2]) >= 0
    np.testing.assert_array_equal(h1[above], h2[above])  # z|z| = z^2 there, bit for bit
    below = np.asarray(xs[:, 2]) < 0
    assert below.sum() > 100 and np.all(h1[below] < 0)
    assert np.any(h2[below] >= 0)  # the paper's lower nappe: "safe" below the apex
    # Continuously differentiable at the apex plane: dh/dz = 2|z| -> 0 from both sides.
    grad = jax.grad(lambda z: one.barriers(jnp.array([0.3, 0.0, z]))[0])
    assert abs(float(grad(1e-4))) <= 2e-4 and abs(float(grad(-1e-4))) <= 2e-4


def test_a_schema_2_quad_config_loads_as_the_double_cone_it_was_trained_with():
    """Schema 2 predates cone_nappes, when every quad barrier was the double
    cone: it migrates to cone_nappes = 2, so stored runs keep loading as what
    they were trained with (and a double-cone quad config equals it)."""
    from dsrl_jax import configs
    from dsrl_jax.experiment import compare

    for name in ("quad", "quad2"):
        now = compare.same_form(configs.get(name).override(**{"env.cone_nappes": 2}))
        old = {**now, "schema": 2,
               "env_config": {k: v for k, v in now["env_config"].items() if k != "cone_nappes"}}
        assert compare.saved_form(old) == now
    d1 = compare.same_form(configs.get("dubins1"))
    assert compare.saved_form({**d1, "schema": 2}) == d1


def test_quad2_refuses_one_nappe():
    with pytest.raises(ValueError, match="cone_nappes"):
        envs.make("quad2", cone_nappes=1)
    with pytest.raises(ValueError, match="cone_nappes must be 1 or 2"):
        envs.make("quad", cone_nappes=3)


@pytest.mark.parametrize("dt", [0.05, 0.1])
def test_a_satisfied_row_keeps_h_on_the_sampled_plant_down_to_the_apex(dt):
    """A satisfied row must imply h(x+) >= (1 - k dt) h(x) on the real step, for
    states within a step of the apex too (z|z|'s second-order term is
    negative only there, and the margin's vertical term covers it); and no
    step that satisfies its row leaves h >= 0 for h < 0, i.e. goes below the
    apex. Float64, so the implication is checked to rounding."""
    env = envs.make("quad", cone_nappes=1, dt=dt)
    cot = 1.0 / math.tan(env.config.cone_half_angle)
    rng = np.random.default_rng(5)
    kappa = 1.0
    with jax.enable_x64(True):
        n = 12000
        xs = _states(rng, n, cot, z_low=0.0)
        lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
        us = rng.uniform(lo, hi, size=(n, 3))
        ws = rng.normal(scale=0.1, size=(n, 3))

        def check(x, u, w):
            A, b = rows.constraint_rows(env, x, w, kappa)
            x_next = env.transition(x, u, w)
            h, h_next = env.barriers(x)[0], env.barriers(x_next)[0]
            return A[0] @ u + b[0], h_next - (1 - kappa * env.dt) * h, h, h_next

        row, slack, h, h_next = (np.asarray(a) for a in jax.vmap(check)(
            jnp.asarray(xs), jnp.asarray(us), jnp.asarray(ws)))
    held = (row >= 0) & (h >= 0)
    near = held & (xs[:, 2] < dt * 3.5)  # within a step of the apex (|d_z| <= 3 + |w|)
    assert held.sum() > 1000 and near.sum() > 50
    assert slack[held].min() >= -1e-9
    assert h_next[held].min() >= -1e-9
