"""DDPG and TD3 as pure functions: config, learner state, init, act, explore, update.

Networks live in ``learner.networks`` and losses in ``learner.losses``. Every
function is pure, so a seed sweep is ``jax.vmap`` over (state, batch, key) with
the config and shield broadcast. Nothing is averaged across seeds.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from dsrl_jax.buffer import Transition
from dsrl_jax.learner.losses import ShieldFn, actor_loss, critic_loss
from dsrl_jax.learner.networks import make_networks
from dsrl_jax.validate import check_fields


@dataclasses.dataclass(frozen=True)
class DDPGConfig:
    """DDPG hyperparameters (frozen; use `dataclasses.replace`).

    Attributes:
        actor_hidden: Actor hidden layer widths.
        critic_hidden: Critic hidden layer widths.
        actor_lr: Actor Adam learning rate (> 0).
        critic_lr: Critic Adam learning rate (> 0).
        gamma: Discount in (0, 1].
        tau: Polyak rate in (0, 1]; 1 copies the online nets.
        batch_size: Minibatch size the trainer samples (>= 1).
        noise: Exploration noise, "gaussian" (default) or "ou".
        noise_std: Gaussian std, in units of the action half-range
            (high - low) / 2, so 0.1 on [-1, 1] is an absolute std of 0.1.
        ou_theta: Ornstein-Uhlenbeck mean reversion per step, in (0, 1].
        ou_sigma: OU innovation std, in units of the action half-range.
        grad_clip_norm: Global-norm gradient clip for both nets; None = off.
        actor_grad_through_shield: Actor loss -Q(s, shield(x, mu(s))) with the
            gradient through the shield; if False, plain DDPG -Q(s, mu(s)).
        lr_decay_updates: Decay both learning rates linearly to
            ``lr_final_scale`` times their value over this many updates, then
            hold (0: constant rates). A small late rate keeps the final policy
            from drifting off a solution it has found.
        lr_final_scale: Final fraction of the learning rates, in (0, 1].
        twin_critics: TD3's clipped double Q: two critics, the target takes
            their minimum (against DDPG's overestimation), the actor
            maximises the first.
        target_noise_std: TD3's target policy smoothing: Gaussian noise (in
            units of the action half-range) on the target action at s',
            clipped to +-``target_noise_clip``, before its shield (0: off).
        target_noise_clip: Clip of that noise, same units (> 0).
        policy_delay: Update the actor and the targets every this many
            critic updates (TD3 uses 2; 1 is DDPG).
        intervention_penalty: Weight of ``||(mu(s) - shield(mu(s))) / half||^2``
            (the rectified action held fixed) in the actor's loss (0: off).
    """

    actor_hidden: tuple[int, ...] = (64, 64)
    critic_hidden: tuple[int, ...] = (64, 64)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 128
    noise: str = "gaussian"
    noise_std: float = 0.1
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    grad_clip_norm: float | None = None
    actor_grad_through_shield: bool = True
    lr_decay_updates: int = 0
    lr_final_scale: float = 0.1
    twin_critics: bool = False
    target_noise_std: float = 0.0
    target_noise_clip: float = 0.5
    policy_delay: int = 1
    intervention_penalty: float = 0.0

    def __post_init__(self):
        check_fields(self, prefix="ddpg.")

        def bad(name, why):
            raise ValueError(f"DDPGConfig.{name}={getattr(self, name)!r}: {why}")

        for name in ("actor_lr", "critic_lr", "gamma", "tau", "noise_std", "ou_theta", "ou_sigma"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                bad(name, "must be a real number")
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not isinstance(widths, tuple) or not all(
                isinstance(w, int) and w > 0 for w in widths
            ):
                bad(name, "must be a tuple of positive ints")
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                bad(name, "learning rate must be > 0")
        for name in ("gamma", "tau"):
            if not 0 < getattr(self, name) <= 1:
                bad(name, "must lie in (0, 1]")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int):
            bad("batch_size", "must be an int")
        if self.batch_size < 1:
            bad("batch_size", "must be >= 1")
        if self.noise not in ("gaussian", "ou"):
            bad("noise", 'must be "gaussian" or "ou"')
        for name in ("noise_std", "ou_sigma"):
            if not getattr(self, name) >= 0:
                bad(name, "noise scale must be >= 0")
        if not 0 < self.ou_theta <= 1:
            bad("ou_theta", "must lie in (0, 1]")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            bad("grad_clip_norm", "must be > 0 or None")
        if (isinstance(self.lr_decay_updates, bool) or not isinstance(self.lr_decay_updates, int)
                or self.lr_decay_updates < 0):
            bad("lr_decay_updates", "must be an int >= 0")
        if not 0 < self.lr_final_scale <= 1:
            bad("lr_final_scale", "must lie in (0, 1]")
        if not isinstance(self.twin_critics, bool):
            bad("twin_critics", "must be True or False")
        if not self.target_noise_std >= 0:
            bad("target_noise_std", "must be >= 0")
        if not self.intervention_penalty >= 0:
            bad("intervention_penalty", "must be >= 0")
        if not self.target_noise_clip > 0:
            bad("target_noise_clip", "must be > 0")
        if (isinstance(self.policy_delay, bool) or not isinstance(self.policy_delay, int)
                or self.policy_delay < 1):
            bad("policy_delay", "must be an int >= 1")


@struct.dataclass
class DDPGState:
    """Learner state of one seed. Bounds are static (they fix the actor)."""

    actor_params: Any
    critic_params: Any
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    step: jax.Array
    action_low: tuple[float, ...] = struct.field(pytree_node=False, default=())
    action_high: tuple[float, ...] = struct.field(pytree_node=False, default=())


def _optimizer(lr: float, config: DDPGConfig) -> optax.GradientTransformation:
    if config.lr_decay_updates > 0:
        lr = optax.linear_schedule(lr, lr * config.lr_final_scale, config.lr_decay_updates)
    adam = optax.adam(lr)
    clip = config.grad_clip_norm
    return adam if clip is None else optax.chain(optax.clip_by_global_norm(clip), adam)


def _static_bounds(low, high) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Bounds as tuples of floats; they must be concrete (env constants)."""
    try:
        lo = np.asarray(low, np.float64).reshape(-1)
        hi = np.asarray(high, np.float64).reshape(-1)
    except jax.errors.TracerArrayConversionError as e:
        raise ValueError("action bounds must be concrete (not traced) arrays") from e
    if lo.shape != hi.shape or lo.size == 0:
        raise ValueError(f"action_low {lo.shape} and action_high {hi.shape} must match")
    if not np.all(lo < hi):
        raise ValueError(f"need action_low < action_high, got {lo} and {hi}")
    return tuple(lo.tolist()), tuple(hi.tolist())


def ddpg_init(
    key: jax.Array, config: DDPGConfig, obs_size: int, action_low, action_high
) -> DDPGState:
    """Initialises networks, copies them into targets, and Adam states.

    Args:
        key: PRNG key; split so the actor and critic get different keys.
        config: Hyperparameters.
        obs_size: Observation dimension o.
        action_low: Lower action bounds, shape (m,) (concrete).
        action_high: Upper action bounds, shape (m,) (concrete).

    Returns:
        A fresh `DDPGState` with `step = 0`.
    """
    low, high = _static_bounds(action_low, action_high)
    actor, critic = make_networks(config, low, high)
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((obs_size,), jnp.float32)
    act0 = jnp.zeros((len(low),), jnp.float32)
    actor_params = actor.init(k_actor, obs)
    critic_params = critic.init(k_critic, obs, act0)
    copy = lambda t: jax.tree.map(jnp.array, t)  # noqa: E731 - own buffers, no aliasing
    return DDPGState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=copy(actor_params),
        target_critic_params=copy(critic_params),
        actor_opt_state=_optimizer(config.actor_lr, config).init(actor_params),
        critic_opt_state=_optimizer(config.critic_lr, config).init(critic_params),
        step=jnp.zeros((), jnp.int32),
        action_low=low,
        action_high=high,
    )


def act(state_or_params, config: DDPGConfig, obs: jax.Array, action_low=None, action_high=None):
    """Deterministic action mu(s) for one observation (o,) or a batch (..., o).

    Args:
        state_or_params: A `DDPGState` (its bounds are used) or actor params
            (then `action_low` / `action_high` are required).
        config: Hyperparameters (for the network shape).
        obs: Observation(s).
        action_low: Bounds, only when raw params are given.
        action_high: Bounds, only when raw params are given.

    Returns:
        The action(s), within [low, high].
    """
    if isinstance(state_or_params, DDPGState):
        params = state_or_params.actor_params
        action_low, action_high = state_or_params.action_low, state_or_params.action_high
    else:
        if action_low is None or action_high is None:
            raise ValueError("act() with raw params needs action_low and action_high")
        params = state_or_params
        action_low, action_high = _static_bounds(action_low, action_high)
    actor, _ = make_networks(config, action_low, action_high)
    return actor.apply(params, obs)


def noise_init(action_size: int) -> jax.Array:
    """Initial exploration noise state (zeros); thread it through `explore`."""
    return jnp.zeros((action_size,), jnp.float32)


def explore(key: jax.Array, config: DDPGConfig, a: jax.Array, low, high, noise_state=None):
    """Adds exploration noise to a and clips to [low, high].

    Gaussian noise (default) ignores and returns `noise_state` unchanged. OU
    noise needs it (from `noise_init`): n' = (1 - theta) n + sigma eps, the
    caller carries n' to the next step and resets it each episode.

    Args:
        key: PRNG key for this step.
        config: Hyperparameters.
        a: Deterministic action, shape (m,) (or batched).
        low: Lower bounds.
        high: Upper bounds.
        noise_state: OU state (same shape as a); optional for Gaussian.

    Returns:
        `(a_noisy, noise_state)`.
    """
    low = jnp.asarray(low, a.dtype)
    high = jnp.asarray(high, a.dtype)
    half = (high - low) / 2
    eps = jax.random.normal(key, a.shape, a.dtype)
    if config.noise == "gaussian":
        noise = config.noise_std * eps
    else:
        if noise_state is None:
            raise ValueError('noise="ou" needs a noise_state (see noise_init)')
        noise = (1 - config.ou_theta) * noise_state + config.ou_sigma * eps
        noise_state = noise
    return jnp.clip(a + half * noise, low, high), noise_state


def polyak(online, target, tau: float):
    """Soft target update theta' <- tau theta + (1 - tau) theta'."""
    return optax.incremental_update(online, target, tau)


def update_metrics_shape(state: DDPGState, batch: Transition) -> dict[str, jax.ShapeDtypeStruct]:
    """The structure of ``ddpg_update``'s metrics, without tracing the update
    (the trainer's warm-up branch returns zeros of it; a trace of the update
    is a sizeable share of a training chunk's trace time). The losses and
    values promote the parameters' dtype with the batch's (float64 under
    x64), the gradient norms keep the parameters'."""
    params = jax.tree.leaves(state.critic_params)[0].dtype
    values = jnp.result_type(params, batch.reward.dtype)
    out = {name: jax.ShapeDtypeStruct((), values) for name in _VALUE_METRICS}
    out.update({name: jax.ShapeDtypeStruct((), params) for name in _GRADIENT_METRICS})
    return {**out, "finite": jax.ShapeDtypeStruct((), jnp.bool_)}


_VALUE_METRICS = ("critic_loss", "actor_loss", "q_mean", "target_mean")
_GRADIENT_METRICS = ("critic_grad_norm", "actor_grad_norm")


def ddpg_update(
    state: DDPGState,
    batch: Transition,
    key: jax.Array,
    config: DDPGConfig,
    shield_fn: ShieldFn | None = None,
    learning_rates: tuple | None = None,
) -> tuple[DDPGState, dict[str, jax.Array]]:
    """One critic step, one actor step (on the updated critic), Polyak targets.

    Args:
        state: Learner state of one seed.
        batch: A `Transition` with leading batch axis B.
        key: PRNG key of TD3's target smoothing noise; plain DDPG is
            deterministic and does not use it.
        config: Hyperparameters (static).
        shield_fn: `shield_fn(x (n,), u (m,)) -> u_r (m,)`, differentiable in
            u; vmapped over the batch. None means identity.
        learning_rates: `(actor_lr, critic_lr)`, traced values allowed (a
            hyperparameter sweep vmaps them); None: the config's.

    Returns:
        `(new_state, metrics)`; metrics are scalars: critic_loss, actor_loss,
        q_mean, target_mean, critic_grad_norm, actor_grad_norm, and `finite`
        (all losses and gradients finite).
    """
    actor_lr, critic_lr = ((config.actor_lr, config.critic_lr) if learning_rates is None
                           else learning_rates)
    # Adam's state does not depend on the rate, so one built with a traced rate
    # updates the state ddpg_init made with the config's.
    actor_opt = _optimizer(actor_lr, config)
    critic_opt = _optimizer(critic_lr, config)

    (c_loss, (q, y)), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic_params, state, batch, config, shield_fn, key
    )
    updates, critic_opt_state = critic_opt.update(c_grads, state.critic_opt_state)
    critic_params = optax.apply_updates(state.critic_params, updates)

    # Actor against the freshly updated critic, as in standard DDPG.
    a_loss, a_grads = jax.value_and_grad(actor_loss)(
        state.actor_params, state.replace(critic_params=critic_params), batch, config, shield_fn
    )
    updates, actor_opt_state = actor_opt.update(a_grads, state.actor_opt_state)
    actor_params = optax.apply_updates(state.actor_params, updates)
    target_actor = polyak(actor_params, state.target_actor_params, config.tau)
    target_critic = polyak(critic_params, state.target_critic_params, config.tau)

    if config.policy_delay > 1:
        # TD3: the actor and both targets move on every policy_delay-th
        # update only; computing and discarding keeps the step branch-free.
        move = (state.step % config.policy_delay) == 0
        keep = lambda new, old: jax.tree.map(  # noqa: E731
            lambda a, b: jnp.where(move, a, b), new, old)
        actor_params = keep(actor_params, state.actor_params)
        actor_opt_state = keep(actor_opt_state, state.actor_opt_state)
        target_actor = keep(target_actor, state.target_actor_params)
        target_critic = keep(target_critic, state.target_critic_params)

    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=target_actor,
        target_critic_params=target_critic,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        step=state.step + 1,
    )
    checks = [jnp.isfinite(c_loss), jnp.isfinite(a_loss)]
    checks += [jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves((c_grads, a_grads))]
    metrics = {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "q_mean": jnp.mean(q),
        "target_mean": jnp.mean(y),
        "critic_grad_norm": optax.global_norm(c_grads),
        "actor_grad_norm": optax.global_norm(a_grads),
        "finite": jnp.all(jnp.stack(checks)),
    }
    return new_state, metrics
