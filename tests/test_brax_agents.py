"""brax agents' actions from the unit box, their policies in the project's
evaluation, and the host-side tally of their training episodes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from brax.envs.wrappers import training as brax_training
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks

from dsrl_jax import ShieldWrapper, configs, envs, evaluate, shield
from dsrl_jax.brax_agents import UnitActionWrapper, policy_from_brax, unit_to_box, wrap_for_training
from experiments import brax_agents as experiment


def test_unit_to_box_maps_the_corners_and_the_centre():
    low, high = np.array([-2.0, -2.0, 6.81]), np.array([2.0, 2.0, 12.81])
    a = jnp.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    # Affine: -1 -> low, 1 -> high, 0 -> the midpoint; exact in binary
    # fractions except 6.81/12.81, which round once (one ulp of 12.81).
    want = np.stack([low, high, 0.5 * (low + high)])
    np.testing.assert_allclose(unit_to_box(a, low, high), want, rtol=0,
                               atol=np.spacing(np.float32(12.81)))


def test_unit_action_wrapper_steps_the_box_action():
    env = ShieldWrapper(envs.make("quad"), "nominal")
    wrapped = UnitActionWrapper(env)
    state = wrapped.reset(jax.random.PRNGKey(0))
    unit = jnp.array([0.3, -0.5, 0.1])
    low, high = env.unwrapped.action_low, env.unwrapped.action_high
    got = jax.jit(wrapped.step)(state, unit)
    # The same operations in one compiled program each: bit for bit the same.
    want = jax.jit(lambda s, a: env.step(s, unit_to_box(a, low, high)))(state, unit)
    np.testing.assert_array_equal(got.pipeline_state, want.pipeline_state)
    with pytest.raises(TypeError, match="dsrl_jax env"):
        UnitActionWrapper(brax_envs.get_environment("fast"))


@pytest.fixture(scope="module")
def brax_policy():
    """An untrained brax PPO policy for two seeds (its own init per seed),
    behind the nominal shield of dubins1."""
    config = configs.get("dubins1")
    env = config.make_env()
    nets = ppo_networks.make_ppo_networks(env.observation_size, env.action_size,
                                          policy_hidden_layer_sizes=(8,))
    make_policy = ppo_networks.make_inference_fn(nets)

    def init(key):
        normalizer = running_statistics.init_state(specs.Array((env.observation_size,),
                                                               jnp.float32))
        # Non-zero output layers, so the actions differ across seeds and states.
        params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(key, p.shape),
                              nets.policy_network.init(key))
        return normalizer, params

    seed_params = [init(jax.random.PRNGKey(s)) for s in range(2)]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *seed_params)
    return config, make_policy, seed_params, policy_from_brax(config, make_policy, stacked)


def test_policy_from_brax_is_the_box_mapped_mode_behind_the_shield(brax_policy):
    config, make_policy, seed_params, policy = brax_policy
    env = policy.env
    x = env.reset(jax.random.PRNGKey(5)).pipeline_state
    raw = [policy.raw_action(env.observation(x), seed) for seed in range(2)]
    assert not np.allclose(raw[0], raw[1])  # each seed acts through its own parameters
    for seed in range(2):
        unit, _ = make_policy(seed_params[seed], deterministic=True)(
            env.observation(x), jax.random.PRNGKey(9))
        proposal = unit_to_box(unit, env.action_low, env.action_high)
        want, _ = shield.rectify(proposal, x, env.disturbance_mean, env, config.shield_params)
        # Both sides run the same operations eagerly: equal bit for bit.
        np.testing.assert_array_equal(policy.act_x(x, seed), want)
    # Behind another shield the same actor is used.
    robust = policy.with_shield("robust")
    np.testing.assert_allclose(robust.raw_action(env.observation(x), 1),
                               policy.raw_action(env.observation(x), 1), rtol=0, atol=0)


def test_policy_from_brax_runs_through_the_evaluation(brax_policy):
    *_, policy = brax_policy
    result = evaluate.evaluate(policy, "nominal", episodes=2)
    assert [e["seed"] for e in result["per_seed"]] == [0, 1]
    assert np.isfinite(result["pooled"]["min_h"]) and result["pooled"]["episodes"] == 4


def test_policy_from_brax_refuses_params_without_a_seed_axis(brax_policy):
    config, make_policy, seed_params, _ = brax_policy
    with pytest.raises(ValueError, match="leading seed axis"):
        policy_from_brax(config, make_policy, seed_params[0])
    one = jax.tree.map(lambda a: jnp.asarray(a)[None], seed_params[0])
    assert policy_from_brax(config, make_policy, one).num_seeds == 1
    with pytest.raises(ValueError, match="omega must have shape"):
        policy_from_brax(config, make_policy, one, omega=jnp.zeros((2, 3)))


def test_redraw_auto_reset_starts_every_episode_from_a_fresh_draw():
    """brax's auto-reset restarts a slot from its first start with its first
    disturbance; wrap_for_training's redraws both when an episode ends, and
    keeps them through the episode."""
    env = envs.make("dubins1")  # start spread and disturbance std > 0
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    zero = jnp.zeros((3, env.action_size))

    def run(wrapped):
        def body(s, _):
            s = wrapped.step(s, zero)
            return s, (s.pipeline_state, s.info["disturbance"], s.done)
        s0 = wrapped.reset(keys)
        _, out = jax.jit(lambda s: jax.lax.scan(body, s, None, length=12))(s0)
        return s0, out

    s0, (x, w, done) = run(wrap_for_training(env, episode_length=4))
    np.testing.assert_array_equal(np.asarray(done)[:, 0], [0, 0, 0, 1] * 3)
    # The state after step t is the next step's: the disturbance step t ran with
    # is the one before it; a done step's output is already the next episode's.
    applied = np.concatenate([np.asarray(s0.info["disturbance"])[None], np.asarray(w)[:-1]])
    for e in range(3):  # constant within an episode (steps 4e .. 4e + 3)
        assert np.all(applied[4 * e:4 * e + 4] == applied[4 * e])
    for last in (3, 7):  # a new start and disturbance in every slot after a done step
        assert np.all(applied[last] != applied[last + 1])
        assert np.all(np.asarray(x[last]) != np.asarray(s0.pipeline_state))
    # brax's own wrap restarts from the first start with the first disturbance.
    b0, (bx, bw, _) = run(brax_training.wrap(env, episode_length=4))
    np.testing.assert_array_equal(bx[3], b0.pipeline_state)
    np.testing.assert_array_equal(bw[3], b0.info["disturbance"])
    with pytest.raises(ValueError, match="randomization_fn"):
        wrap_for_training(env, randomization_fn=lambda sys, rng: (sys, None))


def test_training_tally_counts_steps_and_violating_episodes():
    """Under brax's own training wrappers (episodes of 10 steps, auto-reset), the
    tally's counts equal those taken from the per-step flags directly. The
    probe's cars at full speed cross the wall within 10 steps or not by
    their start draw (fresh per episode), so some episodes violate and some
    do not."""
    base = envs.make("probe")
    tally = experiment.TrainingTally()
    wrap = experiment._wrap_counting(base, tally)
    env = wrap(base, episode_length=10, action_repeat=1, randomization_fn=None)
    untallied = wrap(envs.make("probe"), episode_length=10, action_repeat=1,
                     randomization_fn=None)
    assert not isinstance(untallied, experiment._Tallied)  # brax's eval env
    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 4))
    u = jnp.ones((4, 1))

    def body(s, _):
        s = env.step(s, u)
        return s, (s.metrics["violation"], s.done)

    _, (violation, done) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=42))(state)
    jax.effects_barrier()
    violation, done = np.asarray(violation), np.asarray(done)
    assert tally.steps == 42 * 4 and tally.violating_steps == int(np.sum(violation > 0))
    # Four finished episodes per car; steps 41-42 begin a fifth.
    assert tally.episodes == int(np.sum(done)) == 16
    want = sum(int(np.any(violation[10 * e:10 * e + 10, car] > 0))
               for e in range(4) for car in range(4))
    assert 0 < want < 16
    assert tally.violating_episodes == want


def test_experiment_refuses_unknown_names(capsys):
    assert experiment.main(["--envs", "dubins1,mars"]) == 2
    assert "unknown env" in capsys.readouterr().err
    assert experiment.main(["--seeds", "0"]) == 2


def test_the_committed_brax_table_is_current():
    assert experiment.main(["--check"]) == 0
