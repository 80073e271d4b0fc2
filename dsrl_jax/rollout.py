"""Differentiable shielded rollouts of a deterministic policy.

One ``lax.scan`` over the horizon: observe, act, shield, step (``env.advance``,
the plant step that training's ``env.step`` takes too). It is what the
per-episode evaluation, the worst-case search (paper eq. loss) and
``dsrl_jax.evaluate`` all run, so the three agree by construction.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dsrl_jax import shield as shield_lib


class Rollout(NamedTuple):
    """A shielded trajectory; step arrays have leading axis T.

    Attributes:
        states: (T + 1, n) physical states, the initial one first.
        actions_rl: (T, m) policy actions before the shield.
        actions: (T, m) rectified (executed) actions.
        rewards: (T,) rewards.
        barriers: (T + 1, k) barrier values along the trajectory.
        multipliers: (T, k) shield KKT multipliers (0 where inactive).
        infeasible: (T,) whether the shield's QP was infeasible.
    """

    states: jax.Array
    actions_rl: jax.Array
    actions: jax.Array
    rewards: jax.Array
    barriers: jax.Array
    multipliers: jax.Array
    infeasible: jax.Array


def rollout(env, policy_fn, x0, w, omega_hat, params: shield_lib.ShieldParams, horizon=None,
            noise_key=None):
    """Roll out ``policy_fn(obs) -> u`` through the shield for ``horizon`` steps.

    Args:
        env: a ``dsrl_jax.envs`` environment.
        policy_fn: deterministic policy of one observation.
        x0: initial physical state (n,).
        w: the true disturbance acting on the system (n,), held over the run.
        omega_hat: the disturbance the shield's rows account for (n,).
        params: shield mode and gains.
        horizon: number of steps (default ``env.horizon``).
        noise_key: PRNG key of the per-step noise (needed when the env's
            ``step_noise_std > 0``; one key per step is split from it).

    Returns:
        A ``Rollout``; differentiable in ``x0``, ``w``, ``omega_hat`` and the
        policy's parameters (through the QP's implicit gradient).
    """
    horizon = env.horizon if horizon is None else horizon
    noisy = env.config.step_noise_std > 0
    if noisy and noise_key is None:
        raise ValueError(f"{env.name}: step_noise_std > 0 needs a noise_key for the rollout")
    keys = jax.random.split(noise_key, horizon) if noisy else None

    def step(x, k):
        u_rl = policy_fn(env.observation(x))
        u, info = shield_lib.rectify(u_rl, x, omega_hat, env, params)
        x_next = env.advance(x, u, w, k)
        u = jnp.clip(u, env.action_low, env.action_high)  # what the plant executed
        out = (u_rl, u, env.reward(x, u, x_next), env.barriers(x_next), info.multipliers,
               ~info.feasible)
        return x_next, (x_next, out)

    _, (xs, (u_rl, u, r, h, lam, infeasible)) = jax.lax.scan(step, x0, keys, length=horizon)
    states = jnp.concatenate([x0[None], xs])
    barriers = jnp.concatenate([env.barriers(x0)[None], h])
    return Rollout(states, u_rl, u, r, barriers, lam, infeasible)


def discounted_return(rewards: jax.Array, gamma) -> jax.Array:
    """``sum_k gamma^k R_k``; paper eq. loss is its negative."""
    return jnp.sum(rewards * gamma ** jnp.arange(rewards.shape[-1]), axis=-1)


def reached_goal(env, states: jax.Array) -> jax.Array:
    """Success: the goal distance fell within ``goal_tolerance`` at some step.

    ``states`` (T + 1, n). "Reached" rather than "ended at": a policy under a
    shifted disturbance may be pushed off the goal after reaching it, which is
    a tracking error, not a failure to get there. A policy that never moves
    never succeeds.
    """
    return jnp.min(jax.vmap(env.goal_distance)(states)) <= env.config.goal_tolerance


# Soft-min temperature in units of h: a smooth stand-in for min_t h_t whose
# gradient still reaches the steps near the minimum (the refined adversary's
# and the margin objective's).
SOFTMIN_TEMPERATURE = 0.05


def soft_min(values: jax.Array, temperature=SOFTMIN_TEMPERATURE) -> jax.Array:
    """``-t log sum exp(-v / t)`` over every element: below min v by at most
    ``t log(size)``, and smooth (its gradient reaches every value near the minimum)."""
    return -temperature * jax.nn.logsumexp(-jnp.ravel(values) / temperature)
