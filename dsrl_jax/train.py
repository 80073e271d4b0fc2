"""The compiled training engine: ``make_train(config) -> train(key)``.

An episode (paper Algorithm 1, one pass of the outer loop) is one pure
function: a ``lax.scan`` over the horizon that acts, shields, steps, stores
and updates, then a deterministic evaluation rollout, then the projected
gradient ascent on the worst-case disturbance (``dsrl`` mode; the last
episode's ascent is ``finish``'s refinement when the config asks for one).
Episodes are a ``lax.scan`` of it; seeds are ``jax.vmap`` of the whole
``train(key)``. The
host-side runner (``dsrl_jax.runner``) calls ``run_chunk`` between
checkpoints instead of ``train`` but runs exactly the same episode function.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from dsrl_jax import ball, dro, rollout
from dsrl_jax import hyper as hyper_lib
from dsrl_jax import shield as shield_lib
from dsrl_jax.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from dsrl_jax.configs import Config
from dsrl_jax.learner import ddpg
from dsrl_jax.policy import make_actor


@struct.dataclass
class TrainState:
    """Everything one seed's learner carries between episodes (a pytree).

    Attributes:
        learner: DDPG networks, targets and optimiser states.
        buffer: replay buffer.
        omega: the disturbance the shield accounts for: the learned worst
            case (``dsrl``) or the prior mean (other modes).
        key: PRNG key, split once per episode.
        hyper: the run's traced hyperparameters (ρ, κ, learning rates, the
            ascent step): data, so a vmap over them trains a grid at once.
    """

    learner: ddpg.DDPGState
    buffer: BufferState
    omega: jax.Array
    key: jax.Array
    hyper: hyper_lib.Hyper


class TrainFns(NamedTuple):
    """The pure pieces of a run; ``train`` composes them."""

    init: callable  # (key, hyper=None) -> TrainState; None: the config's values
    run_chunk: callable  # (state, first_episode, num_episodes) -> (state, metrics)
    env: object
    shield_params: shield_lib.ShieldParams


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
    worst_case = dro.make_worst_case(config, env)

    def init(key: jax.Array, hyper: hyper_lib.Hyper | None = None) -> TrainState:
        hyper = hyper_lib.from_config(config) if hyper is None else hyper
        k_learner, k_omega, k_run = jax.random.split(key, 3)
        state = ddpg.ddpg_init(k_learner, dcfg, env.observation_size, lo, hi)
        buffer = buffer_init(_example_transition(env), config.buffer_capacity)
        # Algorithm 1: a random omega in the ball (dsrl); the prior mean otherwise.
        return TrainState(state, buffer, worst_case.init(k_omega, hyper), k_run, hyper)

    def actor_of(state):
        return make_actor(config, state.actor_params)

    def update(learner_state, buffer, key, shield_fn, hyper):
        k_sample, k_update = jax.random.split(key)
        batch = buffer_sample(buffer, k_sample, dcfg.batch_size)
        return ddpg.ddpg_update(learner_state, batch, k_update, dcfg, shield_fn,
                                learning_rates=(hyper.actor_lr, hyper.critic_lr))

    metric_shape = None  # filled lazily: the update's metric structure

    def episode(state: TrainState, episode_index: jax.Array):
        nonlocal metric_shape
        key, k_reset, k_steps, k_eval, k_omega = jax.random.split(state.key, 5)
        env_state = env.reset(k_reset)
        omega_hat, hyper = state.omega, state.hyper
        if config.train_shift > 0:  # a key of its own, so runs without it keep their streams
            shift = ball.sample_in_ball(jax.random.fold_in(k_reset, 1), jnp.zeros_like(center),
                                        config.train_shift * hyper.rho, env.config.shift_dims)
            env_state = env_state.replace(
                info={**env_state.info, "disturbance": env_state.info["disturbance"] + shift})
        omega0 = env_state.info["disturbance"]
        params = hyper.shield_params(config.shield)
        shield_fn = shield_lib.make_shield_fn(env, omega_hat, params)
        if metric_shape is None:
            metric_shape = ddpg.update_metrics_shape(state.learner, state.buffer.data)

        def do_update(learner_state, buffer, k):
            return update(learner_state, buffer, k, shield_fn, hyper)

        def skip(learner_state, buffer, k):
            zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shape)
            return learner_state, zeros

        def step(carry, inputs):
            learner_state, buffer, es, noise = carry
            t, k = inputs
            # A global step count built from scan indices stays unbatched under
            # vmap over seeds, so the warm-up `cond` below stays a real branch.
            gstep = episode_index * horizon + t
            k_noise, k_rand, k_update = jax.random.split(k, 3)
            obs, x = es.obs, es.pipeline_state
            a_noisy, noise = ddpg.explore(k_noise, dcfg, actor_of(learner_state)(obs), lo, hi,
                                             noise)
            a_rand = jax.random.uniform(k_rand, (m,), minval=lo, maxval=hi)
            a = jnp.where(gstep < config.warmup_steps, a_rand, a_noisy)
            a_r, info = shield_lib.rectify(a, x, omega_hat, env, params)
            nxt = env.step(es, a_r)
            buffer = buffer_add(buffer, Transition(
                obs, x, a, a_r, nxt.reward, nxt.obs, nxt.pipeline_state,
                jnp.zeros(()), omega0))
            learner_state, upd = jax.lax.cond(gstep + 1 >= config.warmup_steps, do_update, skip,
                                              learner_state, buffer, k_update)
            out = {"reward": nxt.reward, "h": nxt.metrics["h_min"],
                   "dist": nxt.metrics["goal_distance"],
                   "intervention": jnp.linalg.norm(a_r - a), "infeasible": ~info.feasible,
                   "updated": gstep + 1 >= config.warmup_steps, **upd}
            return (learner_state, buffer, nxt, noise), out

        carry = (state.learner, state.buffer, env_state, ddpg.noise_init(m))
        inputs = (jnp.arange(horizon), jax.random.split(k_steps, horizon))
        (learner_state, buffer, _, _), steps = jax.lax.scan(step, carry, inputs)

        # Deterministic evaluation under fresh prior draws: the reported figures.
        def evaluate(k):
            s0 = env.reset(k)
            traj = rollout.rollout(env, actor_of(learner_state), s0.pipeline_state,
                                   s0.info["disturbance"], omega_hat, params)
            h_min = jnp.min(traj.barriers)
            return (jnp.sum(traj.rewards), h_min, h_min < 0,
                    rollout.reached_goal(env, traj.states))

        ev = jax.vmap(evaluate)(jax.random.split(k_eval, config.eval_episodes))

        ascent = (omega_hat, learner_state, buffer, k_omega, hyper)
        if worst_case.finish is not worst_case.update:  # the last ascent refines omega
            # episode_index comes from the scan, unbatched under vmap: a real branch.
            omega, omega_loss_value = jax.lax.cond(episode_index == config.episodes - 1,
                                                   worst_case.finish, worst_case.update,
                                                   *ascent)
        else:
            omega, omega_loss_value = worst_case.update(*ascent)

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
        return TrainState(learner_state, buffer, omega, key, hyper), metrics

    def run_chunk(state: TrainState, first_episode, num_episodes: int):
        indices = first_episode + jnp.arange(num_episodes)
        return jax.lax.scan(episode, state, indices)

    return TrainFns(init, run_chunk, env, config.shield_params)


def make_train(config: Config):
    """``train(key, hyper=None) -> (final TrainState, per-episode metrics)`` for
    one seed.

    Pure and jit/vmap-able: ``jax.jit(jax.vmap(make_train(cfg)))(keys)`` runs
    a seed sweep, each seed an independent learner; ``hyper`` (a
    ``hyper.Hyper``, None: the config's values) vmapped beside the keys runs
    a hyperparameter grid in the same compiled program.
    """
    fns = make_train_fns(config)

    def train(key: jax.Array, hyper: hyper_lib.Hyper | None = None):
        return fns.run_chunk(fns.init(key, hyper), 0, config.episodes)

    return train
