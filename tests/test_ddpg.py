"""Tests for DDPG with a differentiable shield hook."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsrl_jax.buffer import Transition
from dsrl_jax.learner import (
    Actor,
    Critic,
    DDPGConfig,
    actor_loss,
    critic_loss,
    ddpg_init,
    ddpg_update,
    explore,
    noise_init,
    polyak,
)
from dsrl_jax.learner import act as ddpg_act

O, N, M, B = 4, 3, 2, 32
LOW, HIGH = (-1.0, -0.5), (1.0, 2.0)
CFG = DDPGConfig(actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=B, tau=0.1)
KEY = jax.random.PRNGKey(0)


def clip_shield(x, u):
    return jnp.clip(u, -0.1, 0.1)


def make_batch(key, b=B) -> Transition:
    ks = jax.random.split(key, 8)
    a = jax.random.uniform(ks[2], (b, M), minval=-1.0, maxval=1.0)
    return Transition(
        obs=jax.random.normal(ks[0], (b, O)),
        x=jax.random.normal(ks[1], (b, N)),
        action=a,
        action_rect=jnp.clip(a, -0.5, 0.5),
        reward=jax.random.normal(ks[3], (b,)),
        next_obs=jax.random.normal(ks[4], (b, O)),
        next_x=jax.random.normal(ks[5], (b, N)),
        done=(jax.random.uniform(ks[6], (b,)) < 0.2).astype(jnp.float32),
        omega0=0.1 * jax.random.normal(ks[7], (b, N)),
    )


BATCH = make_batch(jax.random.PRNGKey(1))
_init_jit = jax.jit(ddpg_init, static_argnums=(1, 2, 3, 4))
STATE = _init_jit(KEY, CFG, O, LOW, HIGH)
_update_jit = jax.jit(ddpg_update, static_argnums=(3, 4))


# ---------------------------------------------------------------- init


def test_different_keys_give_different_weights():
    other = _init_jit(jax.random.PRNGKey(1), CFG, O, LOW, HIGH)
    for a, b in zip(
        jax.tree.leaves(STATE.actor_params), jax.tree.leaves(other.actor_params), strict=True
    ):
        if a.ndim == 2:  # kernels (biases start at zero)
            assert not np.allclose(a, b)
    k_actor, k_critic = jax.random.split(KEY)
    actor = Actor(CFG.actor_hidden, LOW, HIGH)
    critic = Critic(CFG.critic_hidden)
    obs, u = jnp.zeros(O), jnp.zeros(M)
    # Actor and critic come from two different split keys, not the same one.
    chex.assert_trees_all_equal(STATE.actor_params, jax.jit(actor.init)(k_actor, obs))
    critic_init = jax.jit(critic.init)
    chex.assert_trees_all_equal(STATE.critic_params, critic_init(k_critic, obs, u))
    assert not np.allclose(
        STATE.critic_params[0]["params"]["Dense_0"]["kernel"],
        critic_init(k_actor, obs, u)[0]["params"]["Dense_0"]["kernel"],
    )
    chex.assert_trees_all_equal(STATE.target_actor_params, STATE.actor_params)
    chex.assert_trees_all_equal(STATE.target_critic_params, STATE.critic_params)
    assert int(STATE.step) == 0


def test_bad_bounds():
    with pytest.raises(ValueError, match="action_low < action_high"):
        ddpg_init(KEY, CFG, O, (0.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="must match"):
        ddpg_init(KEY, CFG, O, (0.0,), (1.0, 1.0))


# ---------------------------------------------------------------- actor / noise

_BOUNDS = [
    ((-1.0,), (1.0,)),
    ((-2.0, 0.3), (-1.5, 7.0)),
    ((1e-3, -100.0, -1.0), (2e-3, 100.0, 0.0)),
]
_SCALES = [1.0, 30.0]
_act_fns = {}


def _act_fn(i):
    """One jitted actor per bound set, so hypothesis examples do not retrace."""
    if i not in _act_fns:
        low, high = _BOUNDS[i]
        cfg = CFG

        def f(key, scale, obs):
            params = Actor(cfg.actor_hidden, low, high).init(key, obs[0])
            # Scaled-up weights saturate the tanh, the hardest case for bounds.
            params = jax.tree.map(lambda p: p * scale, params)
            return ddpg_act(params, cfg, obs, low, high)

        _act_fns[i] = jax.jit(f)
    return _act_fns[i]


@settings(max_examples=40, deadline=None)
@given(
    bounds=st.integers(0, len(_BOUNDS) - 1),
    scale=st.sampled_from(_SCALES),
    seed=st.integers(0, 2**31 - 1),
    obs=st.lists(
        st.floats(-1e8, 1e8, allow_nan=False, width=32) | st.sampled_from([-1e8, 1e8, 0.0]),
        min_size=8 * O,
        max_size=8 * O,
    ),
)
def test_actor_output_within_bounds(bounds, scale, seed, obs):
    low, high = _BOUNDS[bounds]
    obs = jnp.asarray(obs, jnp.float32).reshape(8, O)
    a = np.asarray(_act_fn(bounds)(jax.random.PRNGKey(seed), scale, obs))
    assert a.shape == (8, len(low))
    assert np.all(np.isfinite(a))
    assert np.all(a >= np.float32(low)) and np.all(a <= np.float32(high))


def test_act_with_state_single_and_batched():
    a1 = ddpg_act(STATE, CFG, BATCH.obs[0])
    ab = ddpg_act(STATE, CFG, BATCH.obs)
    chex.assert_shape(a1, (M,))
    chex.assert_shape(ab, (B, M))
    np.testing.assert_allclose(ab[0], a1, rtol=1e-6)
    with pytest.raises(ValueError, match="action_low"):
        ddpg_act(STATE.actor_params, CFG, BATCH.obs)


def test_explore_gaussian_and_ou():
    low, high = jnp.array([-1.0, 0.0]), jnp.array([1.0, 4.0])
    a = jnp.broadcast_to(jnp.array([0.0, 2.0]), (20000, 2))
    keys = jax.random.split(KEY, 20000)
    noisy, ns = jax.jit(jax.vmap(explore, in_axes=(0, None, 0, None, None)), static_argnums=1)(
        keys, CFG, a, low, high
    )
    assert ns is None
    # Std is noise_std times the half-range (1 and 2 here); far from the bounds.
    np.testing.assert_allclose(jnp.std(noisy - a, axis=0), [0.1, 0.2], rtol=0.05)
    hit = explore(KEY, dataclasses.replace(CFG, noise_std=5.0), a[:100], low, high)[0]
    assert jnp.all(hit >= low) and jnp.all(hit <= high)

    ou = dataclasses.replace(CFG, noise="ou", ou_theta=0.2, ou_sigma=0.03)
    with pytest.raises(ValueError, match="noise_state"):
        explore(KEY, ou, a[0], low, high)

    def step(n, k):
        out, n2 = explore(k, ou, jnp.zeros(2), -100.0, 100.0, n)
        return n2, (out, n2)

    scan = jax.jit(lambda n, ks: jax.lax.scan(step, n, ks))
    _, (outs, states) = scan(noise_init(2), jax.random.split(KEY, 4000))
    eps = jax.random.normal(jax.random.split(KEY, 4000)[0], (2,))
    np.testing.assert_allclose(states[0], 0.03 * eps, rtol=1e-6)
    np.testing.assert_allclose(outs, 100.0 * states, rtol=1e-5)  # half-range 100
    # Stationary AR(1) std: sigma / sqrt(1 - (1 - theta)^2).
    np.testing.assert_allclose(jnp.std(states[500:], axis=0), 0.03 / np.sqrt(0.36), rtol=0.1)
    lag1 = np.corrcoef(states[500:-1, 0], states[501:, 0])[0, 1]
    np.testing.assert_allclose(lag1, 0.8, atol=0.05)


# ---------------------------------------------------------------- update mechanics


def test_same_key_bitwise_same_update():
    s1, m1 = _update_jit(STATE, BATCH, KEY, CFG, clip_shield)
    s2, m2 = _update_jit(STATE, BATCH, KEY, CFG, clip_shield)
    chex.assert_trees_all_equal((s1, m1), (s2, m2))
    assert int(s1.step) == 1


def test_polyak_formula_exact():
    new, _ = _update_jit(STATE, BATCH, KEY, CFG, clip_shield)
    # Targets move from the old targets toward the *new* online params.
    expect_a = jax.tree.map(
        lambda p, t: 0.1 * p + 0.9 * t, new.actor_params, STATE.target_actor_params
    )
    expect_c = jax.tree.map(
        lambda p, t: 0.1 * p + 0.9 * t, new.critic_params, STATE.target_critic_params
    )
    chex.assert_trees_all_close(new.target_actor_params, expect_a, rtol=1e-6, atol=1e-7)
    chex.assert_trees_all_close(new.target_critic_params, expect_c, rtol=1e-6, atol=1e-7)
    p, t = {"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([3.0, -2.0])}
    chex.assert_trees_all_equal(polyak(p, t, 1.0), p)
    chex.assert_trees_all_equal(polyak(p, t, 0.25), {"w": jnp.array([2.5, -1.0])})


def test_update_applies_adam_to_the_loss_gradients():
    new, m = _update_jit(STATE, BATCH, KEY, CFG, clip_shield)
    opt = optax.adam(CFG.critic_lr)
    g_c = jax.jit(jax.grad(lambda p: critic_loss(p, STATE, BATCH, CFG, clip_shield)[0]))(
        STATE.critic_params
    )
    up, _ = opt.update(g_c, opt.init(STATE.critic_params))
    critic_params = optax.apply_updates(STATE.critic_params, up)
    chex.assert_trees_all_close(new.critic_params, critic_params, rtol=1e-5, atol=1e-7)
    # The actor step uses the freshly updated critic.
    mid = STATE.replace(critic_params=critic_params)
    g_a = _grad_actor(clip_shield, state=mid)
    up, _ = opt.update(g_a, opt.init(STATE.actor_params))
    chex.assert_trees_all_close(
        new.actor_params, optax.apply_updates(STATE.actor_params, up), rtol=1e-5, atol=1e-7
    )
    assert set(m) >= {"critic_loss", "actor_loss", "q_mean", "finite"}
    assert all(v.shape == () for v in m.values())


def test_critic_target_uses_rectified_next_action():
    actor = Actor(CFG.actor_hidden, LOW, HIGH)
    critic = Critic(CFG.critic_hidden)
    u_next = jnp.clip(actor.apply(STATE.target_actor_params, BATCH.next_obs), -0.1, 0.1)
    q_next = critic.apply(STATE.target_critic_params, BATCH.next_obs, u_next)[:, 0]
    y = BATCH.reward + CFG.gamma * (1 - BATCH.done) * q_next
    q = critic.apply(STATE.critic_params, BATCH.obs, BATCH.action_rect)[:, 0]
    loss, (q_out, y_out) = critic_loss(STATE.critic_params, STATE, BATCH, CFG, clip_shield)
    np.testing.assert_allclose(y_out, y, rtol=1e-6)
    np.testing.assert_allclose(q_out, q, rtol=1e-6)
    np.testing.assert_allclose(loss, jnp.mean((q - y) ** 2), rtol=1e-6)


# ---------------------------------------------------------------- gradients through the shield


_actor_grad_jit = jax.jit(jax.grad(actor_loss), static_argnums=(3, 4))


def _grad_actor(shield_fn, cfg=CFG, state=STATE):
    return _actor_grad_jit(state.actor_params, state, BATCH, cfg, shield_fn)


def test_identity_shield_gradient_equals_plain_ddpg():
    plain = _grad_actor(None)
    chex.assert_trees_all_close(_grad_actor(lambda x, u: u), plain, rtol=1e-6, atol=1e-9)
    off = dataclasses.replace(CFG, actor_grad_through_shield=False)
    chex.assert_trees_all_close(_grad_actor(lambda x, u: u, off), plain, rtol=1e-6, atol=1e-9)


def test_clip_shield_gradient_is_the_chain_rule():
    actor = Actor(CFG.actor_hidden, LOW, HIGH)
    critic = Critic(CFG.critic_hidden)
    mu, vjp_actor = jax.vjp(lambda p: actor.apply(p, BATCH.obs), STATE.actor_params)
    u_r = jnp.clip(mu, -0.1, 0.1)
    dq_du = jax.vmap(jax.grad(lambda s, u: critic.apply(STATE.critic_params, s, u)[0], 1))(
        BATCH.obs, u_r
    )
    inside = (jnp.abs(mu) < 0.1).astype(mu.dtype)  # d clip / d u
    assert 0 < inside.sum() < inside.size  # both branches are exercised
    (expected,) = vjp_actor(-dq_du * inside / B)
    got = _grad_actor(clip_shield)
    chex.assert_trees_all_close(got, expected, rtol=1e-5, atol=1e-8)
    assert not np.allclose(optax.global_norm(got), optax.global_norm(_grad_actor(None)))


def test_flag_false_skips_the_shield():
    off = dataclasses.replace(CFG, actor_grad_through_shield=False)
    chex.assert_trees_all_equal(_grad_actor(clip_shield, off), _grad_actor(None, off))
    # The critic still sees the shield in its target when the flag is off.
    y_on = critic_loss(STATE.critic_params, STATE, BATCH, off, clip_shield)[1][1]
    y_none = critic_loss(STATE.critic_params, STATE, BATCH, off, None)[1][1]
    assert not np.allclose(y_on, y_none)


def test_shield_returning_info_tuple_is_accepted():
    g = _grad_actor(lambda x, u: (jnp.clip(u, -0.1, 0.1), {"active": u > 0.1}))
    chex.assert_trees_all_close(g, _grad_actor(clip_shield), rtol=1e-6)


# ---------------------------------------------------------------- learning behaviour


def _run(cfg, batch, shield_fn, steps):
    @jax.jit
    def go(state):
        return jax.lax.scan(
            lambda s, _: ddpg_update(s, batch, KEY, cfg, shield_fn), state, None, steps
        )

    return go(ddpg_init(KEY, cfg, batch.obs.shape[1], (-1.0,), (1.0,)))


def test_critic_reduces_td_loss_on_fixed_batch():
    cfg = DDPGConfig(actor_hidden=(16,), critic_hidden=(32, 32), critic_lr=3e-3, gamma=0.9)
    batch = make_batch(jax.random.PRNGKey(3), 64)
    batch = batch._replace(action=batch.action[:, :1], action_rect=batch.action_rect[:, :1])
    _, m = _run(cfg, batch, clip_shield, 200)
    assert bool(jnp.all(m["finite"]))
    assert m["critic_loss"][-1] < 0.1 * m["critic_loss"][0]


@pytest.mark.parametrize("through", [True, False])
def test_actor_maximises_quadratic_reward_through_shield(through):
    # One-step bandit (done = 1): Q(s, a_R) = r = -(a_R - 0.2)^2, and the
    # shield shifts every action by -0.3. Through the shield the actor must
    # propose 0.5 so that 0.2 is executed; plain DDPG proposes Q's argmax 0.2.
    a = jax.random.uniform(KEY, (128, 1), minval=-1.0, maxval=1.0)
    ones = jnp.ones((128, 1))
    batch = Transition(ones, ones, a, a - 0.3, -((a[:, 0] - 0.5) ** 2), ones, ones,
                       jnp.ones(128), ones)  # fmt: skip
    cfg = DDPGConfig(actor_hidden=(32, 32), critic_hidden=(32, 32), actor_lr=3e-3,
                     critic_lr=1e-2, tau=0.05, actor_grad_through_shield=through)  # fmt: skip
    state, m = _run(cfg, batch, lambda x, u: u - 0.3 * x[0], 400)
    mu = float(ddpg_act(state, cfg, jnp.ones(1))[0])
    assert m["critic_loss"][-1] < 1e-3
    assert abs(mu - (0.5 if through else 0.2)) < 0.1, mu
    # Q's learned argmax (over executed actions) is what the actor hits.
    us = jnp.linspace(-1, 1, 401)[:, None]
    q = Critic(cfg.critic_hidden).apply(state.critic_params, jnp.ones((401, 1)), us)
    best = float(us[jnp.argmax(q), 0])
    assert abs(mu - (best + 0.3 if through else best)) < 0.03, (mu, best)


# ---------------------------------------------------------------- transforms


def test_vmap_over_seeds_equals_separate_calls():
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    states = jax.jit(jax.vmap(lambda k: ddpg_init(k, CFG, O, LOW, HIGH)))(keys)
    batches = jax.jit(jax.vmap(make_batch))(jax.random.split(jax.random.PRNGKey(8), 4))
    vm = jax.jit(jax.vmap(ddpg_update, in_axes=(0, 0, 0, None, None)), static_argnums=(3, 4))
    out = vm(states, batches, keys, CFG, clip_shield)
    for i in range(4):
        one = _update_jit(
            _init_jit(keys[i], CFG, O, LOW, HIGH),
            jax.tree.map(lambda v, i=i: v[i], batches),
            keys[i],
            CFG,
            clip_shield,
        )
        chex.assert_trees_all_close(
            jax.tree.map(lambda v, i=i: v[i], out), one, rtol=1e-5, atol=1e-7
        )


def test_jit_matches_eager_and_does_not_retrace():
    counted = jax.jit(chex.assert_max_traces(ddpg_update, n=1), static_argnums=(3, 4))
    eager = ddpg_update(STATE, BATCH, KEY, CFG, clip_shield)
    jitted = counted(STATE, BATCH, KEY, CFG, clip_shield)
    chex.assert_trees_all_close(eager, jitted, rtol=1e-5, atol=1e-7)
    s = jitted[0]
    for _ in range(2):
        s, _ = counted(s, BATCH, KEY, CFG, clip_shield)


def test_nan_reward_sets_finite_false():
    _, m = _update_jit(STATE, BATCH, KEY, CFG, clip_shield)
    assert bool(m["finite"])
    bad = BATCH._replace(reward=BATCH.reward.at[3].set(jnp.nan))
    _, m = _update_jit(STATE, bad, KEY, CFG, clip_shield)
    assert not bool(m["finite"])


# ---------------------------------------------------------------- config


@pytest.mark.parametrize(
    "field,value",
    [
        ("actor_lr", 0.0),
        ("actor_lr", "1e-3"),
        ("tau", float("nan")),
        ("critic_lr", -1e-3),
        ("gamma", 0.0),
        ("gamma", 1.5),
        ("tau", 0.0),
        ("tau", 1.01),
        ("batch_size", 0),
        ("noise_std", -0.1),
        ("ou_sigma", -1.0),
        ("ou_theta", 0.0),
        ("noise", "uniform"),
        ("grad_clip_norm", 0.0),
        ("actor_hidden", [64, 64]),
        ("critic_hidden", (64, 0)),
    ],
)
def test_config_validation(field, value):
    """Every bad value is refused with a message that names its field."""
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        DDPGConfig(**{field: value})


def test_config_defaults_and_grad_clip():
    cfg = DDPGConfig()
    assert cfg.actor_hidden == (64, 64) and cfg.actor_grad_through_shield
    assert hash(cfg) == hash(DDPGConfig())  # usable as a static jit argument
    clipped = dataclasses.replace(CFG, grad_clip_norm=1e-3)
    state = _init_jit(KEY, clipped, O, LOW, HIGH)
    # The clip is a stage chained before Adam, so the optimiser state grows.
    assert jax.tree.structure(state.critic_opt_state) != jax.tree.structure(
        STATE.critic_opt_state
    )


def test_linear_lr_decay_reaches_its_final_scale_and_holds():
    """With a constant gradient Adam's step is the learning rate itself, so the
    steps read the schedule: linear from lr to lr * scale over the decay, then flat."""
    from dsrl_jax.learner.ddpg import _optimizer

    cfg = DDPGConfig(lr_decay_updates=10, lr_final_scale=0.1)
    opt = _optimizer(1e-2, cfg)
    params = jnp.zeros(2)
    state = opt.init(params)
    steps = []
    for _ in range(15):
        updates, state = opt.update(jnp.ones(2), state, params)
        steps.append(-float(updates[0]))
    expected = [1e-2 * (1 - 0.9 * min(k, 10) / 10) for k in range(15)]
    np.testing.assert_allclose(steps, expected, rtol=1e-4)
    with pytest.raises(ValueError, match="lr_final_scale"):
        DDPGConfig(lr_final_scale=0.0)
    with pytest.raises(ValueError, match="lr_decay_updates"):
        DDPGConfig(lr_decay_updates=-1)


# ---------------------------------------------------------------- TD3 options

TD3 = dataclasses.replace(CFG, twin_critics=True, target_noise_std=0.2, target_noise_clip=0.3,
                          policy_delay=2)


def test_the_critic_is_an_ensemble_of_one_or_two_independent_heads():
    """One parameter tree per head: DDPG has one, TD3 two that start apart."""
    assert len(STATE.critic_params) == 1
    assert set(STATE.critic_params[0]["params"]) == {"Dense_0", "Dense_1", "Dense_2"}
    twin = _init_jit(KEY, TD3, O, LOW, HIGH)
    assert len(twin.critic_params) == 2
    assert set(twin.critic_params[1]["params"]) == {"Dense_0", "Dense_1", "Dense_2"}
    q = Critic(TD3.critic_hidden, 2).apply(twin.critic_params, BATCH.obs, BATCH.action_rect)
    assert q.shape == (B, 2) and not np.allclose(q[:, 0], q[:, 1])


def test_twin_target_is_the_minimum_of_smoothed_target_heads():
    state = _init_jit(KEY, TD3, O, LOW, HIGH)
    key = jax.random.PRNGKey(5)
    actor, critic = Actor(TD3.actor_hidden, LOW, HIGH), Critic(TD3.critic_hidden, 2)
    low, high = jnp.asarray(LOW), jnp.asarray(HIGH)
    eps = jnp.clip(0.2 * jax.random.normal(key, (B, M)), -0.3, 0.3)
    u_next = jnp.clip(actor.apply(state.target_actor_params, BATCH.next_obs)
                      + (high - low) / 2 * eps, low, high)
    u_next = clip_shield(None, u_next)
    q_next = critic.apply(state.target_critic_params, BATCH.next_obs, u_next).min(axis=-1)
    y = BATCH.reward + TD3.gamma * (1 - BATCH.done) * q_next
    q = critic.apply(state.critic_params, BATCH.obs, BATCH.action_rect)
    loss, (q0, y_out) = critic_loss(state.critic_params, state, BATCH, TD3, clip_shield, key)
    np.testing.assert_allclose(y_out, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q0, q[:, 0], rtol=1e-6)
    np.testing.assert_allclose(
        loss, jnp.mean((q[:, 0] - y) ** 2) + jnp.mean((q[:, 1] - y) ** 2), rtol=1e-5)
    # The noise is drawn from the key: another key, another target.
    _, (_, y_other) = critic_loss(state.critic_params, state, BATCH, TD3, clip_shield,
                                  jax.random.PRNGKey(6))
    assert not np.allclose(y_other, y_out)
    with pytest.raises(ValueError, match="needs a PRNG key"):
        critic_loss(state.critic_params, state, BATCH, TD3, clip_shield)


def test_policy_delay_moves_actor_and_targets_every_second_update():
    state = _init_jit(KEY, TD3, O, LOW, HIGH)
    s1, _ = _update_jit(state, BATCH, jax.random.PRNGKey(1), TD3, clip_shield)  # step 0
    s2, _ = _update_jit(s1, BATCH, jax.random.PRNGKey(2), TD3, clip_shield)  # step 1
    moved = lambda a, b: any(  # noqa: E731
        not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                 strict=True))
    assert moved(s1.actor_params, state.actor_params)
    assert moved(s1.target_critic_params, state.target_critic_params)
    assert moved(s2.critic_params, s1.critic_params)  # the critic moves every update
    assert not moved(s2.actor_params, s1.actor_params)
    assert not moved(s2.target_actor_params, s1.target_actor_params)
    assert not moved(s2.target_critic_params, s1.target_critic_params)
    s3, _ = _update_jit(s2, BATCH, jax.random.PRNGKey(3), TD3, clip_shield)  # step 2
    assert moved(s3.actor_params, s2.actor_params)


@pytest.mark.parametrize("field,value", [("target_noise_std", -0.1), ("target_noise_clip", 0.0),
                                         ("policy_delay", 0), ("policy_delay", 1.5),
                                         ("twin_critics", 1)])
def test_td3_options_validated(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(CFG, **{field: value})


def test_intervention_penalty_is_the_stated_term_and_pulls_the_proposal_back():
    cfg = dataclasses.replace(CFG, intervention_penalty=0.5)
    base = actor_loss(STATE.actor_params, STATE, BATCH, CFG, clip_shield)
    loss = actor_loss(STATE.actor_params, STATE, BATCH, cfg, clip_shield)
    u = Actor(CFG.actor_hidden, LOW, HIGH).apply(STATE.actor_params, BATCH.obs)
    half = (jnp.asarray(HIGH) - jnp.asarray(LOW)) / 2
    gap = (u - clip_shield(None, u)) / half
    np.testing.assert_allclose(loss, base + 0.5 * jnp.mean(jnp.sum(gap**2, -1)), rtol=1e-5)
    # Only the penalty has a gradient where the clip shield blocks every
    # direction; a descent step on it moves the proposal towards the box.
    blocked = dataclasses.replace(cfg, actor_grad_through_shield=True)
    grad = jax.grad(actor_loss)(STATE.actor_params, STATE, BATCH, blocked, lambda x, v: 0 * v)
    step = jax.tree.map(lambda p, g: p - 1e-2 * g, STATE.actor_params, grad)
    after = Actor(CFG.actor_hidden, LOW, HIGH).apply(step, BATCH.obs)
    assert float(jnp.sum(after**2)) < float(jnp.sum(u**2))
    with pytest.raises(ValueError, match="intervention_penalty"):
        dataclasses.replace(CFG, intervention_penalty=-1.0)


@pytest.mark.parametrize("x64", [False, True])
@pytest.mark.parametrize("twin", [False, True])
def test_update_metrics_shape_is_the_updates_own(x64, twin):
    """The trainer's warm-up branch returns zeros of ``update_metrics_shape``
    where the update branch returns the update's metrics: a `cond` needs both
    alike, in float32 and under x64 (where the batch, not the parameters, is
    float64), with one critic head or two."""
    from dsrl_jax.learner.ddpg import update_metrics_shape

    cfg = dataclasses.replace(CFG, twin_critics=twin)
    with jax.enable_x64(x64):
        batch = jax.tree.map(lambda a: jnp.asarray(np.asarray(a), jnp.result_type(float)
                                                   if a.dtype.kind == "f" else a.dtype),
                             BATCH)
        state = ddpg_init(KEY, cfg, O, LOW, HIGH)
        want = jax.eval_shape(lambda s, b: ddpg_update(s, b, KEY, cfg, clip_shield), state,
                              batch)[1]
        assert update_metrics_shape(state, batch) == want
