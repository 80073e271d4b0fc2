"""The worst-case disturbance: the gradient of eq. loss, and what the ascent finds."""

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import dro, envs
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
        loss = jax.jit(lambda om: dro.return_loss(env, policy_fn, params, 0.99, om, x0s, w0s))
        omega = jnp.array([0.1, 0.15, 0.0])
        g = jax.grad(loss)(omega)
        eps = 1e-6
        fd = np.array([(loss(omega.at[i].add(eps)) - loss(omega.at[i].add(-eps))) / (2 * eps)
                       for i in range(3)])
        assert np.linalg.norm(g[:2]) > 1e-3  # omega matters through the active rows
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
