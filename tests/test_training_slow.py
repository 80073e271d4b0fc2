"""Slow learning checks: every env's default config must learn the task safely.

Each test trains the env's tuned default (3 seeds, nominal shield, the env's
default disturbance prior) through ``runner.run``, exactly as
``python -m dsrl_jax train --env E --seeds 3`` does, and checks the
final-window figures of ``summary.json``: evaluation success on every seed
(>= 90%, or >= 90% in the mean with no seed below 70%), no barrier violation
in evaluation or training, and a return far above that of a uniformly random (shielded)
policy measured here. Run with ``pytest -m slow``; CI runs them.

quad2 met the target once its shield was written for the sampled plant
with a lateral lookahead (docs/method.md): final-window success 1.0 / 1.0 /
0.98 on seeds 0-2, no infeasible QP and no violation in any training episode.
Seeds 3 and 4 of the 5-seed comparison do not learn to land (no violation
either), so the learning itself is not yet reliable beyond these seeds.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, runner
from dsrl_jax import shield as shield_lib


def random_policy_return(config, episodes: int = 32) -> float:
    """Mean return of uniformly random actions through the nominal shield."""
    env = config.make_env()
    params = shield_lib.ShieldParams(mode="nominal", kappa=config.class_k)
    omega_hat = env.disturbance_mean
    lo, hi = env.action_low, env.action_high

    def episode(key):
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset)

        def step(s, k):
            a = jax.random.uniform(k, lo.shape, minval=lo, maxval=hi)
            a_r, _ = shield_lib.rectify(a, s.pipeline_state, omega_hat, env, params)
            s = env.step(s, a_r)
            return s, s.reward

        _, rewards = jax.lax.scan(step, state, jax.random.split(k_act, env.horizon))
        return jnp.sum(rewards)

    keys = jax.random.split(jax.random.PRNGKey(123), episodes)
    return float(jnp.mean(jax.jit(jax.vmap(episode))(keys)))


def check_learns(name, tmp_path):
    config = configs.get(name)
    assert config.shield == "nominal"
    summary = runner.run(config, tmp_path / name, seeds=3, progress=False)
    success = np.asarray(summary["success_rate"]["per_seed"])
    violation = np.asarray(summary["violation_rate"]["per_seed"])
    returns = np.asarray(summary["return"]["per_seed"])
    random_return = random_policy_return(config)
    report = (f"{name}: success {success}, violation {violation}, return {returns} "
              f"(random policy {random_return:.1f})")
    assert np.all(success >= 0.9) or (success.mean() >= 0.9 and success.min() >= 0.7), report
    assert np.all(violation == 0.0), report
    # Zero violations in training too (exploration noise included).
    assert np.all(np.asarray(summary["train_violations_per_episode"]["per_seed"]) == 0), report
    # "Far above": the learned return's cost is at most 40% of the random one's.
    assert random_return < 0 and np.all(returns > 0.4 * random_return), report


@pytest.mark.slow
def test_dubins1_default_learns_safely(tmp_path):
    check_learns("dubins1", tmp_path)


@pytest.mark.slow
def test_dubins2_default_learns_safely(tmp_path):
    check_learns("dubins2", tmp_path)


@pytest.mark.slow
def test_quad_default_learns_safely(tmp_path):
    check_learns("quad", tmp_path)


@pytest.mark.slow
def test_quad2_default_learns_safely(tmp_path):
    check_learns("quad2", tmp_path)
