"""The shield modes on the real envs' rows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import envs, rows
from dsrl_jax.shield import ShieldParams, make_shield_fn, rectify

NAMES = ("dubins1", "dubins2", "quad", "quad2")


def _near_barrier_state(name, env):
    if name.startswith("dubins"):
        x = np.zeros(env.state_size)
        x[:2] = [1.5 - 0.58, 1.5 - 0.1]  # just outside the disc, left of it
        if name == "dubins2":
            x[3:5] = [0.8, 0.2]  # moving toward it
        return jnp.asarray(x, jnp.float32)
    x = np.zeros(env.state_size)
    x[:3] = [2.0, 0.0, 2.1]  # close to the cone's surface
    return jnp.asarray(x, jnp.float32)


def _unsafe_action(name, env):
    return env.action_high if name.startswith("dubins") else jnp.array([2.0, 0.0, 6.81])


@pytest.mark.parametrize("name", NAMES)
def test_shield_enforces_rows_and_none_only_clips(name):
    env = envs.make(name)
    x, u = _near_barrier_state(name, env), _unsafe_action(name, env)
    w = jnp.zeros(env.state_size)
    kappa = env.config.kappa
    A, b = rows.constraint_rows(env, x, w, kappa)
    assert float((A @ u + b)[0]) < 0, "test action should violate the row"
    u_r, info = rectify(u, x, w, env, ShieldParams(mode="nominal", kappa=kappa))
    assert bool(info.feasible) and bool(info.active[0])
    assert float((A @ u_r + b)[0]) >= -1e-4
    assert np.all(u_r >= env.action_low - 1e-6) and np.all(u_r <= env.action_high + 1e-6)
    u_none, _ = rectify(u * 3, x, w, env, ShieldParams(mode="none", kappa=kappa))
    np.testing.assert_allclose(u_none, jnp.clip(u * 3, env.action_low, env.action_high))


def test_dsrl_rows_use_the_given_omega():
    env = envs.make("dubins1")
    x, u = _near_barrier_state("dubins1", env), env.action_high
    towards = jnp.array([0.3, 0.0, 0.0])  # pushes the car toward the obstacle
    p = ShieldParams(mode="dsrl", kappa=1.0)
    u0, _ = rectify(u, x, jnp.zeros(3), env, p)
    u1, info = rectify(u, x, towards, env, p)
    A, b = rows.constraint_rows(env, x, towards, 1.0)
    assert float((A @ u1 + b)[0]) >= -1e-4
    # Accounting for the push makes the shield strictly more conservative.
    A0, b0 = rows.constraint_rows(env, x, jnp.zeros(3), 1.0)
    assert float((A0 @ u1 + b0)[0]) > float((A0 @ u0 + b0)[0]) + 0.1


def test_shield_gradient_wrt_omega_matches_finite_differences():
    env = envs.make("dubins1")
    with jax.enable_x64(True):
        x = jnp.asarray(_near_barrier_state("dubins1", env), jnp.float64)
        u = jnp.asarray(env.action_high, jnp.float64)
        p = ShieldParams(mode="dsrl", kappa=1.0)
        f = jax.jit(lambda w: jnp.sum(rectify(u, x, w, env, p)[0] * jnp.array([1.0, 2.0, 3.0])))
        w = jnp.array([0.1, -0.05, 0.0])
        g = jax.jit(jax.grad(f))(w)
        eps = 1e-6
        fd = [(f(w.at[i].add(eps)) - f(w.at[i].add(-eps))) / (2 * eps) for i in range(3)]
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
        assert np.linalg.norm(g[:2]) > 0  # omega really moves the rectified action


def test_robust_mode_is_at_least_as_conservative():
    env = envs.make("dubins1")
    x, u = _near_barrier_state("dubins1", env), env.action_high
    center = jnp.zeros(3)
    nominal, _ = rectify(u, x, center, env, ShieldParams(mode="nominal", kappa=1.0))
    robust, _ = rectify(u, x, center, env, ShieldParams(mode="robust", kappa=1.0, rho=0.3))
    # The robust action satisfies the row for every disturbance in the ball.
    for angle in np.linspace(0, 2 * np.pi, 32, endpoint=False):
        w = 0.3 * jnp.array([np.cos(angle), np.sin(angle), 0.0])
        A, b = rows.constraint_rows(env, x, w, 1.0)
        assert float((A @ robust + b)[0]) >= -1e-4
    A, b = rows.constraint_rows(env, x, center, 1.0)
    assert float((A @ robust + b)[0]) >= float((A @ nominal + b)[0])


def test_make_shield_fn_vmaps_and_differentiates():
    env = envs.make("quad")
    fn = make_shield_fn(env, jnp.zeros(3), ShieldParams(mode="nominal", kappa=1.0))
    xs = jnp.tile(_near_barrier_state("quad", env), (8, 1))
    us = jnp.tile(_unsafe_action("quad", env), (8, 1))
    out = jax.jit(jax.vmap(fn))(xs, us)
    assert out.shape == (8, 3)
    g = jax.grad(lambda u: jnp.sum(fn(xs[0], u)))(us[0])
    assert np.all(np.isfinite(g))


def test_unknown_mode():
    with pytest.raises(ValueError, match="valid: none, nominal, dsrl, robust"):
        ShieldParams(mode="strict")
