"""brax's agents on the envs: actions from the unit box, fresh episodes, and
their policies evaluated by the project's own evaluation.

brax's PPO and SAC act through a tanh: their actions lie in [-1, 1]^m. The
envs' boxes do not (quad's thrust is 6.81-12.81 N), so ``UnitActionWrapper``
maps [-1, 1]^m affinely onto the box before the shield and the plant see the
action. brax's ``AutoResetWrapper`` restarts every env slot from its first
start and keeps its first disturbance draw for the whole training (it
restores ``first_pipeline_state``/``first_obs`` and leaves ``info`` alone);
``wrap_for_training``, passed as a brax trainer's ``wrap_env_fn``, redraws
both for every episode, as the project's own training does.
``policy_from_brax`` turns a trained brax policy (per seed) into a
``LoadedPolicy``, so ``dsrl_jax.evaluate`` puts it behind any shield and
under every shift, on the same episodes as the project's DDPG.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # brax's optional backends, as in envs.base
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from dsrl_jax.configs import Config  # noqa: E402
from dsrl_jax.envs.base import State, Wrapper, plant_of  # noqa: E402
from dsrl_jax.policy import LoadedPolicy, action_bounds  # noqa: E402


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
        base = plant_of(env, "UnitActionWrapper")
        self._low = np.asarray(base.config.action_low, np.float32)
        self._high = np.asarray(base.config.action_high, np.float32)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.asarray(action).astype(state.pipeline_state.dtype)
        return self.env.step(state, unit_to_box(action, self._low, self._high))


class RedrawAutoResetWrapper(Wrapper):
    """brax's auto-reset, but a finished episode restarts from a fresh
    ``reset`` of the plant: a new start state, disturbance draw and noise key
    (every key the plant's ``reset`` puts in ``info``). Wraps a batched
    ``EpisodeWrapper``; ``batched_reset`` is the plant's vmapped ``reset``."""

    def __init__(self, env, batched_reset):
        super().__init__(env)
        self._fresh = batched_reset

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng)  # apart from reset's own
        return state.replace(info={**state.info, "redraw_key": keys})

    def step(self, state: State, action: jax.Array) -> State:
        info = dict(state.info)
        if "steps" in info:  # as brax's auto-reset: a done slot's count starts again
            info["steps"] = jnp.where(state.done, jnp.zeros_like(info["steps"]), info["steps"])
        state = self.env.step(state.replace(info=info, done=jnp.zeros_like(state.done)), action)
        split = jax.vmap(jax.random.split)(state.info["redraw_key"])
        fresh = self._fresh(split[:, 1])
        done = state.done

        def pick(new, old):
            where = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim)) > 0
            return jnp.where(where, new, old)

        info = dict(state.info)
        for name, value in fresh.info.items():
            info[name] = jax.tree.map(pick, value, info[name])
        info["redraw_key"] = split[:, 0]
        return state.replace(pipeline_state=jax.tree.map(pick, fresh.pipeline_state,
                                                         state.pipeline_state),
                             obs=pick(fresh.obs, state.obs), info=info)


def wrap_for_training(env, episode_length: int = 1000, action_repeat: int = 1,
                      randomization_fn=None):
    """brax's ``envs.training.wrap`` with ``RedrawAutoResetWrapper`` in place of
    its auto-reset; pass it as brax's trainers' ``wrap_env_fn``."""
    if randomization_fn is not None:
        raise ValueError("wrap_for_training does not take brax's randomization_fn")
    vmapped = VmapWrapper(env)
    return RedrawAutoResetWrapper(EpisodeWrapper(vmapped, episode_length, action_repeat),
                                  vmapped.reset)


def policy_from_brax(config: Config, make_policy, params, omega=None) -> LoadedPolicy:
    """A brax agent as a ``LoadedPolicy`` behind ``config``'s shield.

    Args:
        config: the env and shield (``config.shield``, ``config.kappa``/``rho``
            via its env config) the agent is evaluated behind.
        make_policy: brax's ``make_inference_fn(networks)`` (PPO or SAC).
        params: brax's policy parameters ``(normalizer, policy)`` (the first
            two of what PPO's or SAC's ``train`` returns) with a leading seed
            axis on every leaf (one trained agent per seed).
        omega: (seeds, n) the shield's disturbance; default the prior's mean.

    The actor is brax's deterministic action (the distribution's mode) mapped
    from the unit box onto the env's (``unit_to_box``), as ``UnitActionWrapper``
    applied it in training.
    """
    low, high = action_bounds(config)
    leads = {int(jnp.shape(leaf)[0]) if jnp.ndim(leaf) else None
             for leaf in jax.tree.leaves(params)}
    if len(leads) != 1 or None in leads:
        raise ValueError("params need a leading seed axis on every leaf, e.g. "
                         "jax.tree.map(lambda a: jnp.asarray(a)[None], params[:2]) for one agent")
    seeds = leads.pop()
    centre = config.make_env().disturbance_mean
    omega = jnp.tile(centre[None], (seeds, 1)) if omega is None else jnp.asarray(omega)
    if omega.shape != (seeds, centre.shape[0]):
        raise ValueError(f"omega must have shape {(seeds, centre.shape[0])}, got {omega.shape}")

    def actor_factory(seed_params):
        act = make_policy(seed_params, deterministic=True)

        def actor(obs):
            # The mode needs no randomness; brax's signature asks for a key.
            unit, _ = act(obs, jax.random.PRNGKey(0))
            return unit_to_box(unit, low, high)

        return actor

    return LoadedPolicy(config, params, omega, actor_factory=actor_factory)
