"""The compiled training engine: ``make_train(config) -> train(key)``.

An episode (paper Algorithm 1, one pass of the outer loop) is one pure
function: a ``lax.scan`` over the horizon that acts, shields, steps, stores
and updates, then a deterministic evaluation rollout, then the projected
gradient ascent on the worst-case disturbance (``dsrl`` mode). Episodes are a
``lax.scan`` of it; seeds are ``jax.vmap`` of the whole ``train(key)``. The
host-side runner (``dsrl_jax.runner``) calls ``run_chunk`` between
checkpoints instead of ``train`` but runs exactly the same episode function.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from dsrl_jax import ddpg, dro, rollout
from dsrl_jax import shield as shield_lib
from dsrl_jax.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from dsrl_jax.configs import Config


@struct.dataclass
class TrainState:
    """Everything one seed's learner carries between episodes (a pytree).

    Attributes:
        learner: DDPG networks, targets and optimiser states.
        buffer: replay buffer.
        omega: the disturbance the shield accounts for: the learned worst
            case (``dsrl``) or the prior mean (other modes).
        key: PRNG key, split once per episode.
    """

    learner: ddpg.DDPGState
    buffer: BufferState
    omega: jax.Array
    key: jax.Array


class TrainFns(NamedTuple):
    """The pure pieces of a run; ``train`` composes them."""

    init: callable  # key -> TrainState
    run_chunk: callable  # (state, first_episode, num_episodes) -> (state, metrics)
    env: object
    shield_params: shield_lib.ShieldParams


def omega_loss(env, policy_fn, params, gamma, omega, x0s, omega0s, horizon=None):
    """Paper eq. loss averaged over prior samples: ``-mean_i sum_k gamma^k R_k``.

    ``omega`` is the shield's parameter only; the true dynamics of rollout i
    use ``omega0s[i]`` from ``x0s[i]``. Differentiable in ``omega`` through
    the rollout scan, the QP's implicit gradient and RK4 (eq. chainerulegradient).
    """

    def one(x0, w0):
        traj = rollout.rollout(env, policy_fn, x0, w0, omega, params, horizon)
        return -rollout.discounted_return(traj.rewards, gamma)

    return jnp.mean(jax.vmap(one)(x0s, omega0s))


def _example_transition(env) -> Transition:
    n, m, o = env.state_size, env.action_size, env.observation_size
    z = jnp.zeros
    return Transition(z(o), z(n), z(m), z(m), z(()), z(o), z(n), z(()), z(n))


def make_train_fns(config: Config) -> TrainFns:
    """Build the pure init / episode-chunk functions of ``config``."""
    env = config.make_env()
    dcfg = config.ddpg
    horizon, m = env.horizon, env.action_size
    lo, hi = env.action_low, env.action_high
    center = env.disturbance_mean
    radius = config.ball_radius
    params = shield_lib.ShieldParams(mode=config.shield, kappa=config.class_k, radius=radius)
    learn_omega = config.shield == "dsrl" and config.omega_steps > 0

    def init(key: jax.Array) -> TrainState:
        k_learner, k_omega, k_run = jax.random.split(key, 3)
        learner = ddpg.ddpg_init(k_learner, dcfg, env.observation_size, lo, hi)
        buffer = buffer_init(_example_transition(env), config.buffer_capacity)
        omega = center
        if learn_omega:  # Algorithm 1: initialise a random omega (in the ball)
            omega = dro.sample_in_ball(k_omega, center, radius, env.config.ambiguity_dims)
        return TrainState(learner, buffer, omega, k_run)

    def actor_fn(learner):
        return lambda obs: ddpg.act(learner, dcfg, obs)

    def omega_loss_of(omega, learner, x0s, omega0s):
        return omega_loss(env, actor_fn(learner), params, dcfg.gamma, omega, x0s, omega0s)

    def ascend(omega, learner, buffer, key):
        def body(omega, k):
            k_x, k_w = jax.random.split(k)
            x0s = jax.vmap(env.sample_initial_state)(jax.random.split(k_x, config.omega_samples))
            omega0s = buffer_sample(buffer, k_w, config.omega_samples).omega0
            loss, grad = jax.value_and_grad(omega_loss_of)(omega, learner, x0s, omega0s)
            # Ascent within the ambiguity set's components only; `where`, not a
            # product, so a component outside the set cannot leak a NaN in.
            grad = jnp.where(env.ambiguity_mask, grad, 0.0)
            new = dro.ascent_step(omega, grad, center, radius, config.omega_lr,
                                  config.omega_normalize)
            return new, loss

        omega, losses = jax.lax.scan(body, omega, jax.random.split(key, config.omega_steps))
        return omega, losses[-1]

    def update(learner, buffer, key, shield_fn):
        k_sample, k_update = jax.random.split(key)
        batch = buffer_sample(buffer, k_sample, dcfg.batch_size)
        return ddpg.ddpg_update(learner, batch, k_update, dcfg, shield_fn)

    metric_shape = None  # filled lazily: the update's metric structure

    def episode(state: TrainState, episode_index: jax.Array):
        nonlocal metric_shape
        key, k_reset, k_steps, k_eval, k_omega = jax.random.split(state.key, 5)
        env_state = env.reset(k_reset)
        omega0 = env_state.info["disturbance"]
        omega_hat = state.omega
        shield_fn = shield_lib.make_shield_fn(env, omega_hat, params)
        if metric_shape is None:
            metric_shape = jax.eval_shape(
                lambda l, b, k: update(l, b, k, shield_fn), state.learner, state.buffer, key)[1]

        def do_update(learner, buffer, k):
            return update(learner, buffer, k, shield_fn)

        def skip(learner, buffer, k):
            return learner, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shape)

        def step(carry, inputs):
            learner, buffer, es, noise = carry
            t, k = inputs
            # A global step count built from scan indices stays unbatched under
            # vmap over seeds, so the warm-up `cond` below stays a real branch.
            gstep = episode_index * horizon + t
            k_noise, k_rand, k_update = jax.random.split(k, 3)
            obs, x = es.obs, es.pipeline_state
            a_noisy, noise = ddpg.explore(k_noise, dcfg, ddpg.act(learner, dcfg, obs), lo, hi,
                                          noise)
            a_rand = jax.random.uniform(k_rand, (m,), minval=lo, maxval=hi)
            a = jnp.where(gstep < config.warmup_steps, a_rand, a_noisy)
            a_r, info = shield_lib.rectify(a, x, omega_hat, env, params)
            nxt = env.step(es, a_r)
            buffer = buffer_add(buffer, Transition(
                obs, x, a, a_r, nxt.reward, nxt.obs, nxt.pipeline_state,
                jnp.zeros(()), omega0))
            learner, upd = jax.lax.cond(gstep + 1 >= config.warmup_steps, do_update, skip,
                                        learner, buffer, k_update)
            out = {"reward": nxt.reward, "h": nxt.metrics["h_min"],
                   "dist": nxt.metrics["goal_distance"],
                   "intervention": jnp.linalg.norm(a_r - a), "infeasible": ~info.feasible,
                   "updated": gstep + 1 >= config.warmup_steps, **upd}
            return (learner, buffer, nxt, noise), out

        carry = (state.learner, state.buffer, env_state, ddpg.noise_init(m))
        inputs = (jnp.arange(horizon), jax.random.split(k_steps, horizon))
        (learner, buffer, _, _), steps = jax.lax.scan(step, carry, inputs)

        # Deterministic evaluation under fresh prior draws: the reported figures.
        def evaluate(k):
            s0 = env.reset(k)
            traj = rollout.rollout(env, actor_fn(learner), s0.pipeline_state,
                                   s0.info["disturbance"], omega_hat, params)
            h_min = jnp.min(traj.barriers)
            return (jnp.sum(traj.rewards), h_min, h_min < 0,
                    rollout.reached_goal(env, traj.states))

        ev = jax.vmap(evaluate)(jax.random.split(k_eval, config.eval_episodes))

        omega, omega_loss_value = omega_hat, jnp.zeros(())
        if learn_omega:
            omega, omega_loss_value = ascend(omega_hat, learner, buffer, k_omega)

        updated = steps["updated"]
        finite = jnp.all(jnp.where(updated, steps["finite"], True))
        finite &= jnp.all(jnp.isfinite(omega))
        n_upd = jnp.maximum(jnp.sum(updated), 1)
        metrics = {
            "return": jnp.sum(steps["reward"]),
            "min_h": jnp.min(steps["h"]),
            "violations": jnp.sum(steps["h"] < 0),
            "success": jnp.min(steps["dist"]) <= env.config.goal_tolerance,
            "intervention": jnp.mean(steps["intervention"]),
            "infeasible": jnp.sum(steps["infeasible"]),
            "critic_loss": jnp.sum(jnp.where(updated, steps["critic_loss"], 0)) / n_upd,
            "actor_loss": jnp.sum(jnp.where(updated, steps["actor_loss"], 0)) / n_upd,
            "eval_return": jnp.mean(ev[0]),
            "eval_min_h": jnp.min(ev[1]),
            "eval_violation_rate": jnp.mean(ev[2]),
            "eval_success_rate": jnp.mean(ev[3]),
            "omega_dist": jnp.linalg.norm(omega - center),
            "omega_loss": omega_loss_value,
            "omega": omega,
            "finite": finite,
        }
        return TrainState(learner, buffer, omega, key), metrics

    def run_chunk(state: TrainState, first_episode, num_episodes: int):
        indices = first_episode + jnp.arange(num_episodes)
        return jax.lax.scan(episode, state, indices)

    return TrainFns(init, run_chunk, env, params)


def make_train(config: Config):
    """``train(key) -> (final TrainState, per-episode metrics)`` for one seed.

    Pure and jit/vmap-able: ``jax.jit(jax.vmap(make_train(cfg)))(keys)`` runs
    a seed sweep, each seed an independent learner.
    """
    fns = make_train_fns(config)

    def train(key: jax.Array):
        return fns.run_chunk(fns.init(key), 0, config.episodes)

    return train
