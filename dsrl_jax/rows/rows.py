"""The rows a shield enforces: sampled-data rows where the env has them, the
continuous-time CBF/HOCBF rows otherwise, minus the discretisation margin."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dsrl_jax.rows import cbf, sampled


def constraint_rows(
    env, x: jax.Array, omega: jax.Array, kappa, discretisation: bool = True
) -> tuple[jax.Array, jax.Array]:
    """Rows ``(A, b)`` with ``A @ u + b >= 0`` enforcing every barrier of ``env``.

    Args:
        env: an environment exposing ``dynamics``, ``barriers`` and
            ``relative_degrees`` (any ``dsrl_jax.envs`` env).
        x: physical state (n,).
        omega: disturbance estimate w_hat (n,) that the rows account for.
        kappa: class-K gain(s) > 0: a scalar, or a pair (k1, k2) for degree 2.
        discretisation: the rows of the zero-order-hold plant
            (``rows.sampled``: its rows where the env defines them, minus its
            margin). False: the paper's continuous-time rows.

    Returns:
        ``A`` (k, m) and ``b`` (k,), differentiable in ``x``, ``omega`` and
        ``kappa``; jit/vmap/grad-composable.
    """
    A, b = unmargined_rows(env, x, omega, kappa, discretisation)
    if discretisation:
        b = b - sampled.margin(env, x, omega, kappa=kappa).astype(b.dtype)
    return A, b


def unmargined_rows(env, x, omega, kappa, discretisation: bool = True):
    """``constraint_rows`` before the margin is subtracted (the robust rows take
    the worst case of these over the ball, and the margin at its own)."""
    n = env.state_size
    if jnp.shape(x) != (n,) or jnp.shape(omega) != (n,):
        raise ValueError(
            f"x and omega must have shape ({n},), got {jnp.shape(x)} and {jnp.shape(omega)}"
        )
    rows = sampled.sampled_rows(env, x, omega, kappa) if discretisation else None
    if rows is not None:
        return rows
    return cbf.continuous_rows(env, x, omega, kappa)
