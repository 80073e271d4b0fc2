"""The worst-case disturbance omega (paper eqs. DROminmaxnormd, loss, GAupdate
and proj), owned here as an optax-style pair of pure functions.

``make_worst_case(config, env) -> WorstCase(init, update)``:

- ``init(key, hyper=None) -> omega``: Algorithm 1's random start inside the
  ball (the prior mean when omega is not learned);
- ``update(omega, learner_state, buffer, key, hyper=None) -> (omega, loss)``:
  the episode's projected gradient ascent on an objective, each step
  ``w <- Proj_B(w + alpha g / ||g||)`` (eq. GAupdate, normalised);
- ``finish(...)``, same signature: the last episode's ascent against the
  final policy, ``config.omega_final_steps`` steps on one fixed sample of the
  objective with a decaying step, the best iterate kept (``update`` when 0).

``hyper`` (a ``dsrl_jax.hyper.Hyper``) gives the radius, the gains and the
step as traced values; None takes the config's.

An objective is a function ``(omega, context) -> loss`` of ``OBJECTIVES``,
chosen by ``config.omega_objective``: ``return`` is the paper's eq. loss over
differentiable rollouts (``return_loss``); ``slack`` is the shield's own value
over replay states (``slack_loss``), which sees safety where the return does
not (``omega_cvar < 1``: over the most corrected share of the states only);
``critic`` is the paper's Algorithm 1 read on replay transitions
(``critic_loss``), the learned critic's value of the shielded action. A new
objective is a new function here, not an edit of the trainer.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dsrl_jax import ball, rollout
from dsrl_jax import hyper as hyper_lib
from dsrl_jax import shield as shield_lib
from dsrl_jax.ball import project_ball, sample_in_ball
from dsrl_jax.buffer import buffer_sample
from dsrl_jax.learner.networks import make_networks
from dsrl_jax.policy import make_actor

# The margin objective's soft-min temperature, in units of h. A trajectory that
# ends resting near the goal spends most of its steps at one barrier value h_g;
# its closest approach h_c < h_g must outweigh those T steps in the soft-min,
# exp(-h_c / t) >> T exp(-h_g / t), i.e. t << (h_g - h_c) / log T: with gaps of
# 0.1 (in h) between the closest approach and the resting value, and T = 200,
# t = 0.01 leaves the resting steps a weight of 200 e^-10 < 1%.
MARGIN_TEMPERATURE = 0.01

__all__ = ["OBJECTIVES", "WorstCase", "ascent_step", "critic_loss", "lower_tail_mean",
           "make_worst_case", "margin_shifts", "project_ball", "refinement_config",
           "return_loss", "sample_in_ball", "shifted_margin", "slack_loss", "tail_count",
           "upper_tail_mean"]


def ascent_step(omega, grad, center, rho, lr, normalize: bool = True):
    """Paper eq. GAupdate: ``w <- Proj_B(w + alpha dL/dw)``.

    With ``normalize`` the step is ``alpha * g / ||g||`` (alpha in units of w):
    the same fixed points on the ball's boundary, but a step size that does
    not depend on the reward scale of the environment.
    """
    direction = ball.normalized(grad) if normalize else grad
    return ball.projected_step(omega, direction, center, rho, lr)


def return_loss(env, actor, shield_params, gamma, omega, x0s, omega0s, horizon=None):
    """Paper eq. loss averaged over prior samples: ``-mean_i sum_k gamma^k R_k``.

    ``omega`` is the shield's parameter only; the true dynamics of rollout i
    use ``omega0s[i]`` from ``x0s[i]``. Differentiable in ``omega`` through
    the rollout scan, the QP's implicit gradient and RK4 (eq. chainerulegradient).
    """

    def one(x0, w0):
        traj = rollout.rollout(env, actor, x0, w0, omega, shield_params, horizon)
        return -rollout.discounted_return(traj.rewards, gamma)

    return jnp.mean(jax.vmap(one)(x0s, omega0s))


def tail_count(size: int, share: float) -> int:
    """How many of ``size`` values CVaR_share keeps: ``ceil(share * size)``, at least one."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f"share must be in (0, 1], got {share}")
    # Rounded first: 0.07 * 100 is 7.000000000000001 in floating point, not 8 states.
    return max(1, math.ceil(round(share * size, 9)))


def upper_tail_mean(values: jax.Array, share: float = 1.0) -> jax.Array:
    """CVaR_share of ``values`` (one axis): the mean of the largest
    ``tail_count(len, share)`` of them; ``share = 1`` is the mean.
    ``share`` is static: it fixes how many values are kept."""
    count = tail_count(values.shape[0], share)
    if count == values.shape[0]:
        return jnp.mean(values)
    return jnp.mean(jax.lax.top_k(values, count)[0])


def lower_tail_mean(values: jax.Array, share: float) -> jax.Array:
    """The mean of the smallest ``tail_count(len, share)`` of ``values`` (one
    axis): CVaR_share of the lower tail. ``share`` is static."""
    return -upper_tail_mean(-values, share)


def slack_loss(env, actor, shield_params, omega, xs, obs, share: float = 1.0):
    """The shield's own value over states: ``mean_i ||u_R(x_i; omega) - u_i||^2``,
    or with ``share < 1`` its CVaR: the mean over the ``share`` of states where
    the shield moves the proposal most (``upper_tail_mean``), so omega follows
    the most critical states rather than the typical one.

    ``u_i = clip(actor(obs_i))`` is the policy's proposal and ``u_R`` the
    shield's answer for rows built with ``omega``. The QP's optimal value grows
    as its feasible set shrinks, so its omega-gradient (by the envelope
    theorem ``-2 sum_j lam_j grad_omega b_j`` per state) tightens exactly the
    rows that are active: maximising it moves omega towards the disturbance
    that makes the shield work hardest where the policy goes, without a
    rollout. Differentiable through the QP's implicit gradient.
    """
    lo, hi = env.action_low, env.action_high

    def one(x, o):
        u = jnp.clip(actor(o), lo, hi)
        u_r, _ = shield_lib.rectify(u, x, omega, env, shield_params)
        return jnp.sum(jnp.square(u_r - u))

    return upper_tail_mean(jax.vmap(one)(xs, obs), share)


def critic_loss(env, actor, q_value, shield_params, omega, xs, obs):
    """The critic's value of the shielded action: ``-mean_i Q(s_i, u_R(x_i; omega))``.

    Paper Algorithm 1 evaluates its loss at transitions drawn from the replay
    buffer; through a learned critic ``q_value(obs, u) -> scalar`` that needs
    no rollout. For one active row ``a.u + b(omega) >= 0`` (box inactive) the
    shield moves u to the row's plane, so the gradient is
    ``(q . a / ||a||^2) grad_omega b`` with ``q = dQ/du``: omega tightens a row
    only where the critic wants to cross it. Like the return, it measures
    what the shield costs, not how close the plant comes to the barrier.
    """
    lo, hi = env.action_low, env.action_high

    def one(x, o):
        u = jnp.clip(actor(o), lo, hi)
        u_r, _ = shield_lib.rectify(u, x, omega, env, shield_params)
        return q_value(o, u_r)

    return -jnp.mean(jax.vmap(one)(xs, obs))


def shifted_margin(env, actor, shield_params, omega, x0s, omega0s, shifts,
                   share: float = 0.0, temperature: float = MARGIN_TEMPERATURE):
    """The shielded plant's safety margin under shifted plants: over rollouts i
    of the soft-min over steps of the barriers, where rollout i's plant is
    ``omega0s[i] + shifts[i]`` and the shield's rows assume ``omega``, the
    mean of the lowest ``share`` of them (CVaR_share, ``lower_tail_mean``), or
    with ``share = 0`` their soft-min.

    Maximised over omega in the ball with shifts of size rho in many
    directions, it picks the one belief whose shield keeps the most threatened
    of those plants furthest from the barrier: the ball's worst case for
    safety enters as the plants' shifts (the inner infimum, sampled), and
    omega is the single-level answer to it. ``temperature`` (units of h)
    smooths the minima so every rollout and step near the minimum gets
    gradient; the soft-min is below the minimum by at most
    ``temperature * log(count)``. A share > 0 averages over the most
    threatened plants instead of following the single worst one of the
    sample. Differentiable in omega through the rollout scan and the QP's
    implicit gradient.
    """

    def one(x0, w0, shift):
        traj = rollout.rollout(env, actor, x0, w0 + shift, omega, shield_params)
        return rollout.soft_min(traj.barriers, temperature)

    margins = jax.vmap(one)(x0s, omega0s, shifts)
    if share > 0:
        return lower_tail_mean(margins, share)
    return rollout.soft_min(margins, temperature)


def margin_shifts(env, key, rho, count: int) -> jax.Array:
    """The margin objective's plant shifts: rho times ``count`` directions
    spread over the sphere of the env's ``shift_dims``, turned by a random
    rotation drawn from ``key`` (``ball.rotated_directions``)."""
    return rho * ball.rotated_directions(key, env.state_size, env.config.shift_dims, count)


class Context(NamedTuple):
    """What an objective may read: the run's config and env, the shield (with
    the run's traced gains and radius), the learner's state, the replay
    buffer, a PRNG key and the ball's (traced) radius."""

    config: object
    env: object
    shield_params: object
    learner: object
    buffer: object
    key: jax.Array
    rho: jax.Array | float


def _return_objective(omega, ctx: Context):
    """eq. loss at fresh initial states and prior draws w0 from the buffer."""
    cfg = ctx.config
    k_x, k_w = jax.random.split(ctx.key)
    x0s = jax.vmap(ctx.env.sample_initial_state)(jax.random.split(k_x, cfg.omega_samples))
    omega0s = buffer_sample(ctx.buffer, k_w, cfg.omega_samples).omega0
    actor = make_actor(cfg, ctx.learner.actor_params)
    return return_loss(ctx.env, actor, ctx.shield_params, cfg.ddpg.gamma, omega, x0s, omega0s)


def _slack_objective(omega, ctx: Context):
    """``slack_loss`` at ``omega_states`` replay states under the current actor."""
    cfg = ctx.config
    batch = buffer_sample(ctx.buffer, ctx.key, cfg.omega_states)
    actor = make_actor(cfg, ctx.learner.actor_params)
    return slack_loss(ctx.env, actor, ctx.shield_params, omega, batch.x, batch.obs,
                      cfg.omega_cvar)


def _margin_objective(omega, ctx: Context):
    """``shifted_margin`` from ``omega_shifts`` fresh initial states and prior
    draws from the buffer, the plants shifted by rho in ``omega_shifts``
    directions spread over the sphere of the env's ``shift_dims``, randomly
    turned at every step (``ball.rotated_directions``)."""
    cfg, env = ctx.config, ctx.env
    count = cfg.omega_shifts
    k_x, k_w, k_d = jax.random.split(ctx.key, 3)
    x0s = jax.vmap(env.sample_initial_state)(jax.random.split(k_x, count))
    omega0s = buffer_sample(ctx.buffer, k_w, count).omega0
    shifts = margin_shifts(env, k_d, ctx.rho, count).astype(omega0s.dtype)
    actor = make_actor(cfg, ctx.learner.actor_params)
    return shifted_margin(env, actor, ctx.shield_params, omega, x0s, omega0s, shifts,
                          cfg.omega_shift_share)


def _critic_objective(omega, ctx: Context):
    """``critic_loss`` at ``omega_states`` replay states under the current
    actor, with the pessimistic (min over heads) value of the learner's critic."""
    cfg = ctx.config
    batch = buffer_sample(ctx.buffer, ctx.key, cfg.omega_states)
    learner = ctx.learner
    _, critic = make_networks(cfg.ddpg, learner.action_low, learner.action_high)

    def q_value(obs, u):
        return jnp.min(critic.apply(learner.critic_params, obs, u))

    actor = make_actor(cfg, learner.actor_params)
    return critic_loss(ctx.env, actor, q_value, ctx.shield_params, omega, batch.x,
                       batch.obs)


OBJECTIVES = {"return": _return_objective, "slack": _slack_objective,
              "critic": _critic_objective, "margin": _margin_objective}


def refinement_config(config):
    """The config the final refinement's objective reads: every sample count
    of an ascent step (``omega_samples``, ``omega_states``, ``omega_shifts``)
    times ``omega_final_scale``."""
    scale = config.omega_final_scale
    return config.override(omega_samples=scale * config.omega_samples,
                           omega_states=scale * config.omega_states,
                           omega_shifts=scale * config.omega_shifts)


class WorstCase(NamedTuple):
    """The optax-style pure functions that own omega: ``init`` and ``update``
    (the pair), and ``finish``, the last episode's ``update`` (``update``
    itself when there is no refinement)."""

    init: callable  # (key, hyper=None) -> omega
    update: callable  # (omega, learner, buffer, key, hyper=None) -> (omega, last loss)
    finish: callable  # as update, for the last episode


def make_worst_case(config, env) -> WorstCase:
    """omega's ``init``, ``update`` and ``finish`` for ``config`` (dsrl learns
    it by ascent on ``OBJECTIVES[config.omega_objective]``; other modes, or
    ``omega_steps = 0``, keep the prior mean; ``finish`` is ``update`` unless
    ``config.omega_final_steps > 0``)."""
    center = env.disturbance_mean
    learn = config.shield == "dsrl" and config.omega_steps > 0
    loss_fn = OBJECTIVES[config.omega_objective]

    def hyper_of(hyper):
        return hyper_lib.from_config(config) if hyper is None else hyper

    def init(key, hyper=None):
        if not learn:
            return center
        return sample_in_ball(key, center, hyper_of(hyper).rho, env.config.ambiguity_dims)

    def value_and_step(omega, ctx, rho, lr):
        loss, grad = jax.value_and_grad(loss_fn)(omega, ctx)
        # Ascent within the ambiguity set's components only; `where`, not a
        # product, so a component outside the set cannot leak a NaN in.
        grad = jnp.where(env.ambiguity_mask, grad, 0.0)
        return loss, ascent_step(omega, grad, center, rho, lr, config.omega_normalize)

    def update(omega, learner_state, buffer, key, hyper=None):
        if not learn:
            return omega, jnp.zeros(())
        hyper = hyper_of(hyper)
        rho, params = hyper.rho, hyper.shield_params(config.shield)

        def body(omega, k):
            ctx = Context(config, env, params, learner_state, buffer, k, rho)
            loss, omega = value_and_step(omega, ctx, rho, hyper.omega_lr)
            return omega, loss

        omega, losses = jax.lax.scan(body, omega, jax.random.split(key, config.omega_steps))
        return omega, losses[-1]

    steps = config.omega_final_steps
    final_config = refinement_config(config) if learn and steps > 0 else None

    def finish(omega, learner_state, buffer, key, hyper=None):
        hyper = hyper_of(hyper)
        rho, params = hyper.rho, hyper.shield_params(config.shield)
        # One key for every step: the same starts, prior draws and shifts
        # (common random numbers), so the objective is one deterministic
        # function and its iterates compare fairly; the decaying step lets
        # the iterates settle instead of circling a maximum at a fixed step.
        ctx = Context(final_config, env, params, learner_state, buffer, key, rho)

        def body(carry, k):
            omega, best, best_loss = carry
            lr = hyper.omega_lr * (1.0 - k / steps)
            loss, nxt = value_and_step(omega, ctx, rho, lr)
            better = loss > best_loss
            best = jnp.where(better, omega, best)
            return (nxt, best, jnp.where(better, loss, best_loss)), None

        start = (omega, omega, jnp.asarray(-jnp.inf, omega.dtype))
        (last, best, best_loss), _ = jax.lax.scan(body, start, jnp.arange(steps))
        last_loss = loss_fn(last, ctx)
        better = last_loss > best_loss
        return jnp.where(better, last, best), jnp.where(better, last_loss, best_loss)

    # Without a refinement the last episode's ascent is `update` itself, the
    # same function, so the trainer traces no branch for it.
    return WorstCase(init, update, finish if learn and steps > 0 else update)
