"""The learner's networks: a deterministic actor and an ensemble of critics.

The critic is always an ensemble of ``heads`` independent MLPs (one parameter
tree per head): one head is DDPG, two are TD3's twin critics, and every loss
has one code path.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class Actor(nn.Module):
    """Deterministic policy mu(s): MLP, tanh output mapped onto [low, high]."""

    hidden: Sequence[int]
    action_low: Sequence[float]
    action_high: Sequence[float]

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        dtype = jnp.result_type(obs.dtype, jnp.float32)  # float even for int obs
        low = jnp.asarray(self.action_low, dtype)
        high = jnp.asarray(self.action_high, dtype)
        z = obs.astype(dtype)
        for width in self.hidden:
            z = nn.relu(nn.Dense(width)(z))
        # Small last layer: the initial policy sits mid-range, unsaturated.
        z = nn.Dense(low.shape[-1], kernel_init=nn.initializers.uniform(3e-3))(z)
        a = (high + low) / 2 + (high - low) / 2 * jnp.tanh(z)
        # Rounding in the affine map can step past a bound; clip is exact there.
        return jnp.clip(a, low, high)


class QNet(nn.Module):
    """One action-value head Q(s, a): MLP on the concatenation [s, a]."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        z = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            z = nn.relu(nn.Dense(width)(z))
        return nn.Dense(1)(z)[..., 0]


class _NamedHeads(nn.Module):
    """Initialises ``heads`` QNets as named submodules: each head's key is
    derived from the critic key and its name, so heads differ."""

    hidden: Sequence[int]
    heads: int

    @nn.compact
    def __call__(self, obs, action):
        return [QNet(self.hidden, name=f"head_{i}")(obs, action) for i in range(self.heads)]


class Critic:
    """An ensemble of ``heads`` QNets; ``apply`` returns Q of shape (..., heads).

    The parameters are a tuple with one QNet parameter tree per head, applied
    head by head. Stacking them along a leading axis (for a vmap over heads)
    changes how XLA fuses the float32 matmuls of the training step, and with
    it their rounding, so one head would no longer reproduce plain DDPG.
    """

    def __init__(self, hidden: Sequence[int], heads: int = 1):
        if heads < 1:
            raise ValueError(f"heads must be >= 1, got {heads}")
        self.hidden, self.heads = tuple(hidden), heads
        self._net = QNet(self.hidden)

    def init(self, key: jax.Array, obs: jax.Array, action: jax.Array) -> tuple:
        """One parameter tree per head (a tuple of length ``heads``)."""
        if self.heads == 1:
            return (self._net.init(key, obs, action),)
        named = _NamedHeads(self.hidden, self.heads).init(key, obs, action)["params"]
        return tuple({"params": named[f"head_{i}"]} for i in range(self.heads))

    def apply(self, params: tuple, obs: jax.Array, action: jax.Array) -> jax.Array:
        if len(params) != self.heads:
            raise ValueError(f"expected {self.heads} critic heads, got {len(params)}")
        return jnp.stack([self._net.apply(p, obs, action) for p in params], axis=-1)


def make_networks(config, low, high) -> tuple[Actor, Critic]:
    """The actor and critic of a ``DDPGConfig`` for static action bounds."""
    heads = 2 if config.twin_critics else 1
    return Actor(config.actor_hidden, low, high), Critic(config.critic_hidden, heads)
