"""DDPG/TD3 losses with a differentiable shield hook (pure functions).

The critic learns Q(s, a_R) on the *rectified* (executed) action; its target
rectifies the target policy's action at s' as well. The actor maximises
Q(s, shield(x, mu(s))), differentiating through the shield by default.
``shield_fn(x, u) -> u_r`` acts on one physical state and one action and is
vmapped over the batch here; ``None`` is the identity.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dsrl_jax.buffer import Transition
from dsrl_jax.learner.networks import make_networks

ShieldFn = Callable[[jax.Array, jax.Array], Any]


def rectify_batch(shield_fn: ShieldFn | None, x: jax.Array, u: jax.Array) -> jax.Array:
    """``shield_fn`` over a batch; shields that return ``(u_r, info)`` are accepted."""
    if shield_fn is None:
        return u
    out = jax.vmap(shield_fn)(x, u)
    return out[0] if isinstance(out, tuple) else out


def critic_loss(critic_params, state, batch: Transition, config, shield_fn=None,
                key: jax.Array | None = None):
    """TD loss sum_heads MSE(Q_h(s, a_R), y), y = r + gamma (1 - done) min_h Q'_h(s', u').

    ``u' = shield(x', mu'(s'))``, smoothed first by clipped Gaussian noise when
    ``config.target_noise_std > 0`` (TD3), which needs ``key``. One head is
    DDPG's target; two give TD3's clipped double Q.

    Returns:
        ``(loss, (q, y))`` with q (the first head) and y of shape (B,).
    """
    actor, critic = make_networks(config, state.action_low, state.action_high)
    next_u = actor.apply(state.target_actor_params, batch.next_obs)
    if config.target_noise_std > 0:
        if key is None:
            raise ValueError("target_noise_std > 0 needs a PRNG key")
        low = jnp.asarray(state.action_low, next_u.dtype)
        high = jnp.asarray(state.action_high, next_u.dtype)
        eps = config.target_noise_std * jax.random.normal(key, next_u.shape, next_u.dtype)
        eps = jnp.clip(eps, -config.target_noise_clip, config.target_noise_clip)
        next_u = jnp.clip(next_u + (high - low) / 2 * eps, low, high)
    # The executed action at s' would be rectified too.
    next_u = rectify_batch(shield_fn, batch.next_x, next_u)
    next_q = jnp.min(critic.apply(state.target_critic_params, batch.next_obs, next_u), axis=-1)
    y = jax.lax.stop_gradient(batch.reward + config.gamma * (1 - batch.done) * next_q)
    # The critic learns on the executed (rectified) action, not the proposal.
    q = critic.apply(critic_params, batch.obs, batch.action_rect)
    return jnp.sum(jnp.mean((q - y[:, None]) ** 2, axis=0)), (q[:, 0], y)


def actor_loss(actor_params, state, batch: Transition, config, shield_fn=None):
    """-mean Q_0(s, shield(x, mu(s))), or -mean Q_0(s, mu(s)) without the gradient
    through the shield (``config.actor_grad_through_shield``), plus the optional
    intervention penalty."""
    actor, critic = make_networks(config, state.action_low, state.action_high)
    proposal = actor.apply(actor_params, batch.obs)
    through = config.actor_grad_through_shield
    u = rectify_batch(shield_fn, batch.x, proposal) if through else proposal
    loss = -jnp.mean(critic.apply(state.critic_params, batch.obs, u)[..., 0])
    if config.intervention_penalty > 0:
        # Where a row is active, dQ/du_RL vanishes along its normal, so nothing
        # keeps the proposal from drifting into the blocked region and
        # saturating there; pull it back towards what the shield runs.
        rect = u if through else rectify_batch(shield_fn, batch.x, proposal)
        half = (jnp.asarray(state.action_high) - jnp.asarray(state.action_low)) / 2
        gap = (proposal - jax.lax.stop_gradient(rect)) / half
        loss = loss + config.intervention_penalty * jnp.mean(jnp.sum(gap**2, axis=-1))
    return loss
