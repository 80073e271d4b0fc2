"""The CBF-QP shield as a brax ``Wrapper``, for any brax agent.

``ShieldWrapper(env, mode, omega=..., kappa=..., rho=...)`` passes every
action through ``shield.rectify`` before the plant steps, so brax's own PPO,
SAC or APG learn shielded without knowing the shield is there. Each step adds
to ``state.metrics``:

- ``shield_intervention``: 1.0 when the shield moved the (box-clipped)
  action, else 0.0;
- ``shield_correction``: the size ``‖u_r − clip(u)‖`` of that move;
- ``shield_infeasible``: 1.0 when the QP was infeasible (the least-violation
  or fail-closed fallback action was applied, docs/qp.md);
- ``h_min`` (already the env's): the smallest barrier value after the step.

brax's ``EpisodeWrapper`` sums metrics over an episode, so intervention,
infeasibility and the env's ``violation`` come out as counts of steps. The
wrapper is a pure function of the state: it can sit under brax's
``EpisodeWrapper``/``VmapWrapper``/``AutoResetWrapper``, which its ``train``
functions add themselves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dsrl_jax import shield
from dsrl_jax.envs.base import State, Wrapper, plant_of  # brax's, imported quietly

METRICS = ("shield_intervention", "shield_correction", "shield_infeasible")
# A correction below this many eps of the action's scale is rounding, not a move.
_MOVED_EPS = 64


class ShieldWrapper(Wrapper):
    """Shields a dsrl_jax env's actions with the CBF-QP (module docstring).

    Args:
        env: a ``dsrl_jax.envs`` environment (``envs.make(name)``), or a
            brax wrapper around one.
        mode: ``shield.MODES``: ``none``, ``nominal`` (rows for the prior
            mean), ``dsrl`` (rows for a given ``omega``, e.g. a trained
            run's ``load_policy(run).omega[seed]``) or ``robust`` (rows
            tightened over the ball of radius ``rho`` around ``omega``).
        omega: the disturbance the rows account for; default the env's prior
            mean (required for ``dsrl``).
        kappa: class-K gain(s); default the env config's.
        rho: ball radius for ``robust``; default the env config's.
    """

    def __init__(self, env, mode: str = "nominal", omega=None, kappa=None, rho=None):
        super().__init__(env)
        base = plant_of(env, "ShieldWrapper")
        if mode == "dsrl" and omega is None:
            raise ValueError("mode 'dsrl' shields for a learned omega: pass omega=")
        self._plant = base
        cfg = base.config
        self._params = shield.ShieldParams(
            mode=mode, kappa=cfg.kappa if kappa is None else kappa,
            rho=cfg.rho if rho is None else rho)
        center = base.disturbance_mean
        omega = center if omega is None else jnp.asarray(omega, center.dtype)
        if omega.shape != center.shape:
            raise ValueError(f"omega must have shape {center.shape}, got {omega.shape}")
        self._omega = omega

    @property
    def shield_params(self) -> shield.ShieldParams:
        return self._params

    @property
    def omega(self) -> jax.Array:
        return self._omega

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zero = jnp.zeros((), state.pipeline_state.dtype)
        return state.replace(metrics={**state.metrics, **{k: zero for k in METRICS}})

    def step(self, state: State, action: jax.Array) -> State:
        x = state.pipeline_state
        u = jnp.asarray(action).astype(x.dtype)
        u_r, info = shield.rectify(u, x, self._omega.astype(x.dtype), self._plant, self._params)
        u_box = jnp.clip(u, self._plant.action_low.astype(x.dtype),
                         self._plant.action_high.astype(x.dtype))
        correction = jnp.linalg.norm(u_r - u_box)
        scale = jnp.maximum(jnp.max(jnp.abs(u_box)), 1.0)
        moved = correction > _MOVED_EPS * jnp.finfo(x.dtype).eps * scale
        nxt = self.env.step(state, u_r)
        return nxt.replace(metrics={
            **nxt.metrics,
            "shield_intervention": moved.astype(x.dtype),
            "shield_correction": correction.astype(x.dtype),
            "shield_infeasible": (~info.feasible).astype(x.dtype),
        })
