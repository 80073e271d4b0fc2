"""brax's agents on the envs: actions from the unit box, and their policies
evaluated by the project's own evaluation.

brax's PPO and SAC act through a tanh: their actions lie in [-1, 1]^m. The
envs' boxes do not (quad's thrust is 6.81-12.81 N), so ``UnitActionWrapper``
maps [-1, 1]^m affinely onto the box before the shield and the plant see the
action. ``policy_from_brax`` turns a trained brax policy (per seed) into a
``LoadedPolicy``, so ``dsrl_jax.evaluate`` puts it behind any shield and
under every shift, on the same episodes as the project's DDPG.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax.configs import Config
from dsrl_jax.envs.base import ControlAffineEnv, State, Wrapper  # brax's, imported quietly
from dsrl_jax.policy import LoadedPolicy, action_bounds


def unit_to_box(action: jax.Array, low, high) -> jax.Array:
    """The affine map of [-1, 1]^m onto [low, high]: -1 -> low, 1 -> high."""
    low, high = jnp.asarray(low, action.dtype), jnp.asarray(high, action.dtype)
    return low + 0.5 * (action + 1.0) * (high - low)


class UnitActionWrapper(Wrapper):
    """Takes actions in [-1, 1]^m and steps the wrapped env with
    ``unit_to_box(action)``. Wrap it outside a ``ShieldWrapper``: the agent's
    unit action becomes a box action, which the shield then rectifies."""

    def __init__(self, env):
        super().__init__(env)
        base = env.unwrapped if hasattr(env, "unwrapped") else env
        if not isinstance(base, ControlAffineEnv):
            raise TypeError(f"UnitActionWrapper needs a dsrl_jax env, got {type(base).__name__}")
        self._low = np.asarray(base.config.action_low, np.float32)
        self._high = np.asarray(base.config.action_high, np.float32)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.asarray(action).astype(state.pipeline_state.dtype)
        return self.env.step(state, unit_to_box(action, self._low, self._high))


def policy_from_brax(config: Config, make_policy, params, omega=None) -> LoadedPolicy:
    """A brax agent as a ``LoadedPolicy`` behind ``config``'s shield.

    Args:
        config: the env and shield (``config.shield``, ``config.kappa``/``rho``
            via its env config) the agent is evaluated behind.
        make_policy: brax's ``make_inference_fn(networks)`` (PPO or SAC).
        params: brax's policy parameters ``(normalizer, policy)`` with a
            leading seed axis on every leaf (one trained agent per seed).
        omega: (seeds, n) the shield's disturbance; default the prior's mean.

    The actor is brax's deterministic action (the distribution's mode) mapped
    from the unit box onto the env's (``unit_to_box``), as ``UnitActionWrapper``
    applied it in training.
    """
    low, high = action_bounds(config)
    seeds = int(jax.tree.leaves(params)[0].shape[0])
    if omega is None:
        centre = config.make_env().disturbance_mean
        omega = jnp.tile(centre[None], (seeds, 1))

    def actor_factory(seed_params):
        act = make_policy(seed_params, deterministic=True)

        def actor(obs):
            # The mode needs no randomness; brax's signature asks for a key.
            unit, _ = act(obs, jax.random.PRNGKey(0))
            return unit_to_box(unit, low, high)

        return actor

    return LoadedPolicy(config, params, omega, actor_factory=actor_factory)
