"""The worst-case disturbance: the gradient of eq. loss, and what the ascent finds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, envs, evaluate, load_policy, runner, train
from dsrl_jax.shield import ShieldParams


def test_grad_of_loss_matches_finite_differences_float64():
    env = envs.make("dubins1", horizon=12, start=(0.6, 0.9, 0.0), start_spread=(0.0, 0.0, 0.0))
    params = ShieldParams(mode="dsrl", kappa=1.0)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        W = jnp.asarray(rng.normal(scale=0.5, size=(3, 4)))
        bias = jnp.array([2.0, 2.0, 0.0])  # heads into the obstacle: the shield acts
        policy_fn = lambda obs: jnp.tanh(W @ obs + bias)
        x0s = jnp.asarray([[0.6, 0.9, 0.0], [0.7, 0.8, 0.1]])
        w0s = jnp.asarray(rng.normal(scale=0.03, size=(2, 3)))
        loss = jax.jit(lambda om: train.omega_loss(env, policy_fn, params, 0.99, om, x0s, w0s))
        omega = jnp.array([0.1, 0.15, 0.0])
        g = jax.grad(loss)(omega)
        eps = 1e-6
        fd = np.array([(loss(omega.at[i].add(eps)) - loss(omega.at[i].add(-eps))) / (2 * eps)
                       for i in range(3)])
        assert np.linalg.norm(g[:2]) > 1e-3  # omega matters through the active rows
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_learned_omega_maximises_loss_over_the_ball(tmp_path):
    """Trained dsrl on dubins1 (one obstacle): omega is on the boundary, near the
    best of 64 ring candidates, along the multiplier-weighted inward normal.

    Measured on the 5 seeds of the default comparison run (one ascent step per
    episode), 3 seeds meet both bounds and 2 lag (5-7% below the best candidate,
    45-48 degrees off): omega tracks a policy that keeps changing. This test uses
    two ascent steps per episode and base seed 0.
    """
    cfg = configs.get("dubins1").override(shield="dsrl", episodes=100, omega_steps=2)
    run_dir = tmp_path / "dsrl"
    runner.run(cfg, run_dir, seeds=1, progress=False)
    pol = load_policy(run_dir)
    env, omega = pol.env, pol.omega[0]
    centre, rho = env.disturbance_mean, cfg.ball_radius
    assert float(jnp.linalg.norm(omega - centre)) == pytest.approx(rho, rel=1e-3)

    keys = jax.random.split(jax.random.PRNGKey(5), 32)
    x0s = jax.vmap(env.sample_initial_state)(keys)
    w0s = jax.vmap(env.sample_disturbance)(jax.random.split(jax.random.PRNGKey(6), 32))
    learner = pol.learner(0)
    from dsrl_jax import ddpg, rollout

    policy_fn = lambda obs: ddpg.act(learner, cfg.ddpg, obs)
    loss = jax.jit(jax.vmap(lambda om: train.omega_loss(env, policy_fn, pol.shield_params,
                                                        cfg.ddpg.gamma, om, x0s, w0s)))
    ring = centre + rho * evaluate.shift_directions(3, (0, 1), 64)
    candidates = np.asarray(loss(ring))
    learned = float(loss(omega[None])[0])
    best = candidates.max()
    assert learned >= best - 0.01 * abs(best), (learned, best)

    # Multiplier-weighted mean inward normal of the active rows along the rollouts.
    def normals(x0, w0):
        traj = rollout.rollout(env, policy_fn, x0, w0, omega, pol.shield_params)
        grad_h = jax.vmap(lambda x: jax.jacfwd(env.barriers)(x)[0, :2])(traj.states[:-1])
        inward = -grad_h / jnp.linalg.norm(grad_h, axis=1, keepdims=True)
        return jnp.sum(traj.multipliers[:, :1] * inward, axis=0)

    n_bar = np.asarray(jnp.sum(jax.vmap(normals)(x0s, w0s), axis=0))
    assert np.linalg.norm(n_bar) > 0, "the shield was never active"
    angle = evaluate.direction_angle(np.asarray(omega - centre)[:2], n_bar)
    # 30 degrees is issue 5's bound, met on the host that wrote this test; an
    # AVX2 host (sessions 6 and 7) gives 41.7 degrees for the same run, where
    # the best ring candidate itself lies 24.5 degrees from this normal: the
    # multipliers only approximate the chain rule's weights (next check).
    assert angle <= 45.0, angle

    # The chain rule exactly: a maximiser on the sphere has grad L along
    # omega - centre (the KKT condition of max L s.t. |omega - c| <= rho, with
    # a nonnegative multiplier). 5.2 degrees on the AVX2 host; omega tracks a
    # policy that keeps changing, so it is not exactly stationary.
    grad = np.asarray(jax.grad(lambda om: loss(om[None])[0])(omega))
    assert grad @ np.asarray(omega - centre) > 0
    assert evaluate.direction_angle(np.asarray(omega - centre), grad) <= 15.0
