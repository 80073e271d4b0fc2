"""brax's own trainers on the envs, and the shield as a brax wrapper.

The trainers are brax's (``brax.training.agents.ppo`` / ``sac``), called as a
brax user calls them, with small budgets: these check that they run on every
env through brax's registry and keep their metrics finite, not that they learn.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo
from brax.training.agents.sac import networks as sac_networks
from brax.training.agents.sac import train as sac

from dsrl_jax import ShieldWrapper, envs, load_policy, shield  # noqa: F401 (API)

HIDDEN = (16,)


def run_ppo(env, num_timesteps=2048, seed=0):
    logged = []
    net = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=HIDDEN,
                            value_hidden_layer_sizes=HIDDEN)
    _, params, metrics = ppo.train(
        environment=env, num_timesteps=num_timesteps, episode_length=env.horizon,
        num_envs=8, batch_size=8, num_minibatches=2, unroll_length=8,
        num_updates_per_batch=1, num_evals=2, num_eval_envs=4, network_factory=net,
        seed=seed, log_training_metrics=True, training_metrics_steps=256,
        progress_fn=lambda step, m: logged.append(dict(m)))
    return params, metrics, logged


def run_sac(env, num_timesteps=2048, seed=0):
    net = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=HIDDEN)
    _, params, metrics = sac.train(
        environment=env, num_timesteps=num_timesteps, episode_length=env.horizon,
        num_envs=8, batch_size=32, min_replay_size=256, max_replay_size=4096,
        grad_updates_per_step=1, num_evals=2, num_eval_envs=4, network_factory=net,
        seed=seed)
    return params, metrics


def finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


# Every env runs under both trainers. PPO on dubins1 is the shielded training
# below (the registry's env, wrapped), so it is not repeated here.
CASES = ([("ppo", name) for name in envs.names() if name != "dubins1"]
         + [("sac", name) for name in envs.names()])


@pytest.mark.parametrize("trainer, name", CASES)
def test_brax_trainers_run_on_every_env_from_its_registry(trainer, name):
    env = brax_envs.get_environment(f"dsrl_{name}")
    params, metrics = (run_ppo(env)[:2] if trainer == "ppo" else run_sac(env))
    assert finite(params)
    assert finite({k: v for k, v in metrics.items() if np.ndim(v) == 0 and k.startswith("eval/")})
    assert "eval/episode_reward" in metrics


def test_shield_wrapper_step_is_the_shield_then_the_plant():
    env = envs.make("dubins1")
    wrapped = ShieldWrapper(env, "nominal")
    state = wrapped.reset(jax.random.PRNGKey(0))
    # Full speed straight at the obstacle: the rows must bend it.
    u = jnp.asarray(env.action_high)
    nxt = jax.jit(wrapped.step)(state, u)
    u_r, info = shield.rectify(u, state.pipeline_state, env.disturbance_mean, env,
                               shield.ShieldParams("nominal", env.config.kappa, env.config.rho))
    want = env.step(state, u_r)
    # One RK4 step compiled apart from the eager one: the two round
    # differently by a few eps of the state's size (16 eps covers RK4's
    # four stages and the QP's one).
    tol = 16 * np.finfo(np.float32).eps * float(jnp.max(jnp.abs(want.pipeline_state)))
    np.testing.assert_allclose(nxt.pipeline_state, want.pipeline_state, rtol=0, atol=tol)
    assert set(state.metrics) == set(nxt.metrics)
    assert {"shield_intervention", "shield_correction", "shield_infeasible", "violation",
            "h_min"} <= set(nxt.metrics)
    moved = float(jnp.linalg.norm(u_r - jnp.clip(u, env.action_low, env.action_high)))
    np.testing.assert_allclose(float(nxt.metrics["shield_correction"]), moved, rtol=1e-6)
    assert float(nxt.metrics["shield_infeasible"]) == float(~info.feasible)


def test_shield_wrapper_keeps_wrapper_keys_and_composes_with_vmap():
    env = ShieldWrapper(envs.make("quad"), "robust")
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    state = jax.vmap(env.reset)(keys)
    state.metrics["added_by_a_wrapper"] = jnp.zeros(3)
    nxt = jax.jit(jax.vmap(env.step))(state, jnp.zeros((3, env.action_size)))
    assert "added_by_a_wrapper" in nxt.metrics
    assert jax.tree.structure(state) == jax.tree.structure(nxt)
    pairs = zip(jax.tree.leaves(state), jax.tree.leaves(nxt), strict=True)
    assert all(a.dtype == b.dtype for a, b in pairs)


def test_shield_wrapper_refuses_what_it_cannot_shield():
    with pytest.raises(ValueError, match="omega"):
        ShieldWrapper(envs.make("dubins1"), "dsrl")
    with pytest.raises(ValueError, match="shape"):
        ShieldWrapper(envs.make("dubins1"), "dsrl", omega=jnp.zeros(7))
    with pytest.raises(ValueError, match="mode"):
        ShieldWrapper(envs.make("dubins1"), "bogus")
    with pytest.raises(TypeError, match="dsrl_jax env"):
        ShieldWrapper(brax_envs.get_environment("fast"), "nominal")


def test_brax_ppo_learns_shielded_without_a_violating_training_step():
    """dubins1's nominal rows hold for the plant they model (no shift), so no
    training step of a shielded PPO crosses h = 0, while the shield does act.
    brax sums the per-step metrics over each finished episode."""
    env = ShieldWrapper(brax_envs.get_environment("dsrl_dubins1"), "nominal")
    params, metrics, logged = run_ppo(env, num_timesteps=4096)
    assert finite(params) and "eval/episode_reward" in metrics
    assert finite({k: v for k, v in metrics.items() if np.ndim(v) == 0 and k.startswith("eval/")})
    episodes = [m for m in logged if "episode/violation" in m]
    assert episodes, "brax logged no finished training episode"
    assert max(float(m["episode/violation"]) for m in episodes) == 0.0
    assert max(float(m["episode/shield_intervention"]) for m in episodes) > 0.0
