"""The CBF-QP safety shield (paper eq. minnorm) and its modes.

``rectify`` projects the policy's action onto the box intersected with the
CBF rows built for a disturbance estimate ``omega_hat``. What ``omega_hat`` is
decides the mode (docs/method.md, "Shield modes"):

- ``none``: no shield, the action is only clipped to the box.
- ``nominal``: ``omega_hat`` = mean of the prior samples (the paper's
  deterministic / uncertainty-agnostic baseline).
- ``dsrl``: ``omega_hat`` = the learned worst-case omega (the paper's method).
- ``robust``: rows tightened to their worst case over the ambiguity ball
  around ``omega_hat`` for every state (``dsrl_jax.rows.robust_rows``).

The caller chooses ``omega_hat``; the shield itself only differs between
``none``, the plain rows (``nominal``/``dsrl``) and the tightened rows.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from dsrl_jax import qp, rows

MODES = ("none", "nominal", "dsrl", "robust")


@struct.dataclass
class ShieldParams:
    """How to build the shield's rows.

    Attributes:
        mode: one of ``MODES`` (static).
        kappa: class-K gain(s): scalar or (k1, k2).
        rho: ambiguity ball radius, used by the ``robust`` mode only.
    """

    mode: str = struct.field(pytree_node=False, default="nominal")
    kappa: jax.Array | float | tuple = 1.0
    rho: jax.Array | float = 0.0

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown shield mode {self.mode!r}; valid: {', '.join(MODES)}")


class ShieldInfo(NamedTuple):
    """Diagnostics of one rectification.

    Attributes:
        active: (k,) rows active at the solution.
        feasible: whether box and rows intersect (False: least-violation action).
        violation: total squared row violation at the returned action.
        multipliers: (k,) KKT multipliers of the rows.
        rows_A, rows_b: the rows used (after any robust tightening).
    """

    active: jax.Array
    feasible: jax.Array
    violation: jax.Array
    multipliers: jax.Array
    rows_A: jax.Array
    rows_b: jax.Array


def shield_rows(env, x: jax.Array, omega_hat: jax.Array, params: ShieldParams, u_rl=None):
    """The rows ``A u + b >= 0`` the shield enforces in mode ``params.mode``
    (``u_rl``, the proposal, for robust rows that depend on it)."""
    if params.mode == "robust":
        return rows.robust_rows(env, x, omega_hat, params.kappa, params.rho, u_ref=u_rl)
    return rows.constraint_rows(env, x, omega_hat, params.kappa)


def rectify(
    u_rl: jax.Array, x: jax.Array, omega_hat: jax.Array, env, params: ShieldParams
) -> tuple[jax.Array, ShieldInfo]:
    """The rectified action ``u_r = argmin ||u - u_rl||^2`` s.t. box and CBF rows.

    Args:
        u_rl: the policy's (possibly noisy) action (m,).
        x: physical state (n,).
        omega_hat: the disturbance the rows account for (n,).
        env: a ``dsrl_jax.envs`` environment.
        params: shield mode and gains.

    Returns:
        ``(u_r, info)``; ``u_r`` is differentiable in ``u_rl``, ``x``,
        ``omega_hat`` and the gains (implicit differentiation of the QP).
    """
    lo, hi = env.action_low.astype(u_rl.dtype), env.action_high.astype(u_rl.dtype)
    k = env.num_barriers
    if params.mode == "none":
        A = jnp.zeros((k, env.action_size), u_rl.dtype)
        b = jnp.zeros((k,), u_rl.dtype)
        zeros = jnp.zeros((k,), u_rl.dtype)
        info = ShieldInfo(zeros > 0, jnp.array(True), jnp.zeros((), u_rl.dtype), zeros, A, b)
        return jnp.clip(u_rl, lo, hi), info
    A, b = shield_rows(env, x, omega_hat, params, u_rl)
    u_r, qp_info = qp.solve(u_rl, A.astype(u_rl.dtype), b.astype(u_rl.dtype), lo, hi)
    info = ShieldInfo(
        qp_info.active, qp_info.feasible, qp_info.violation, qp_info.multipliers, A, b
    )
    return u_r, info


def make_shield_fn(env, omega_hat: jax.Array, params: ShieldParams):
    """``shield_fn(x, u) -> u_r`` closing over env, omega_hat and params.

    This is the hook the DDPG update takes: it rectifies the actor's action
    inside the actor loss so the policy gradient flows through the QP.
    """

    def shield_fn(x, u):
        return rectify(u, x, omega_hat, env, params)[0]

    return shield_fn
