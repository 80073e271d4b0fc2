"""CBF and HOCBF constraint rows by automatic differentiation.

For ``x' = f(x) + g(x) u + w`` and barriers ``h_j(x) >= 0`` with linear class-K
gains, each barrier gives one row ``a_j . u + b_j >= 0`` (paper eqs. cbfeqt and
minimaxcbf; the HOCBF definition of Xiao and Belta for relative degree 2):

- r = 1: ``H = dh/dx (f + g u + w) + k1 h``
  -> ``a = dh/dx g``, ``b = dh/dx (f + w) + k1 h``.
- r = 2: ``psi1 = dh/dx (f + w) + k1 h``, ``H = dpsi1/dx (f + g u + w) + k2 psi1``
  -> ``a = dpsi1/dx g``, ``b = dpsi1/dx (f + w) + k2 psi1``.

The disturbance w is treated as a constant parameter (the episode's w is held
fixed), so it has no time derivative in psi1's derivative. All Lie
derivatives come from ``jax.jacfwd`` of the env's own ``barriers`` and
``dynamics``: nothing is hand-coded per environment.

These rows hold the continuous-time condition at the sampling instant only.
An env whose zero-order-hold step can cross ``h = 0`` while they hold
supplies its own rows for the sampled plant (``sampled_data_rows``, used
by ``dubins2`` and ``quad2``) and/or a margin (``discretisation_margin``, used
by ``quad`` and with those rows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def split_kappa(kappa) -> tuple[jax.Array, jax.Array]:
    """``(k1, k2)`` from a scalar (k1 = k2) or a pair of class-K gains."""
    if isinstance(kappa, (tuple, list)):
        if len(kappa) != 2:
            raise ValueError(f"kappa must be a scalar or a pair (k1, k2), got {kappa!r}")
        return jnp.asarray(kappa[0]), jnp.asarray(kappa[1])
    kappa = jnp.asarray(kappa)
    if kappa.shape == (2,):
        return kappa[0], kappa[1]
    if kappa.shape != ():
        raise ValueError(f"kappa must be a scalar or a pair (k1, k2), got shape {kappa.shape}")
    return kappa, kappa


def first_order_terms(env, x: jax.Array, omega: jax.Array, k1) -> jax.Array:
    """``psi1(x) = dh/dx (f(x) + w) + k1 h(x)`` for every barrier, shape (k,)."""
    f, _ = env.dynamics(x)
    h, lie = jax.jvp(env.barriers, (x,), (f + omega,))
    return lie + k1 * h


def constraint_rows(
    env, x: jax.Array, omega: jax.Array, kappa, discretisation: bool = True
) -> tuple[jax.Array, jax.Array]:
    """Rows ``(A, b)`` with ``A @ u + b >= 0`` enforcing every barrier of ``env``.

    Args:
        env: an environment exposing ``dynamics``, ``barriers`` and
            ``relative_degrees`` (any ``dsrl_jax.envs`` env).
        x: physical state (n,).
        omega: disturbance estimate w_hat (n,) that the rows account for.
        kappa: scalar class-K gain, or a pair (k1, k2) for relative degree 2.
        discretisation: use the rows of the zero-order-hold plant: the env's
            ``sampled_data_rows`` where it defines them, minus its
            ``discretisation_margin`` (the bound on the step's terms the
            rows leave out; zero for envs that define none). False: the
            paper's continuous-time rows.

    Returns:
        ``A`` (k, m) and ``b`` (k,), differentiable in ``x``, ``omega`` and
        ``kappa``; jit/vmap/grad-composable.
    """
    A, b = unmargined_rows(env, x, omega, kappa, discretisation)
    if discretisation:
        b = b - env.discretisation_margin(x, omega, kappa=kappa).astype(b.dtype)
    return A, b


def unmargined_rows(env, x, omega, kappa, discretisation: bool = True):
    """``constraint_rows`` before the margin is subtracted.

    The robust shield takes the worst case of these over the ambiguity ball
    and subtracts the margin at the ball's own worst case.
    """
    n = env.state_size
    if jnp.shape(x) != (n,) or jnp.shape(omega) != (n,):
        raise ValueError(
            f"x and omega must have shape ({n},), got {jnp.shape(x)} and {jnp.shape(omega)}"
        )
    sampled = env.sampled_data_rows(x, omega, kappa) if discretisation else None
    if sampled is not None:
        return sampled
    return continuous_rows(env, x, omega, kappa)


def continuous_rows(env, x, omega, kappa) -> tuple[jax.Array, jax.Array]:
    """The continuous-time CBF/HOCBF rows of the module docstring (no margin)."""
    degrees = tuple(env.relative_degrees)
    if not degrees or any(r not in (1, 2) for r in degrees):
        raise ValueError(f"need one relative degree (1 or 2) per barrier, got {degrees}")
    k1, k2 = split_kappa(kappa)
    f, g = env.dynamics(x)
    drift = f + omega
    rows_a, rows_b = [], []

    if 1 in degrees:
        h, jac_h = env.barriers(x), jax.jacfwd(env.barriers)(x)
        rows_a.append(jac_h @ g)
        rows_b.append(jac_h @ drift + k1 * h)
    if 2 in degrees:
        psi1 = lambda y: first_order_terms(env, y, omega, k1)  # noqa: E731
        value, jac_psi = psi1(x), jax.jacfwd(psi1)(x)
        rows_a.append(jac_psi @ g)
        rows_b.append(jac_psi @ drift + k2 * value)

    # Each branch computed all k barriers; keep the one matching each degree.
    # Degrees are static, so this selection costs nothing at run time.
    branch = {r: i for i, r in enumerate(sorted(set(degrees)))}
    A = jnp.stack([rows_a[branch[r]][j] for j, r in enumerate(degrees)])
    b = jnp.stack([rows_b[branch[r]][j] for j, r in enumerate(degrees)])
    return A, b


def barrier_condition(env, x, u, omega, kappa) -> jax.Array:
    """``H_j(x, u, w)`` for every barrier: the value each row constrains to >= 0."""
    A, b = constraint_rows(env, x, omega, kappa)
    return A @ u + b
