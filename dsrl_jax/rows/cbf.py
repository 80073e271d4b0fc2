"""Continuous-time CBF and HOCBF rows by automatic differentiation.

For ``x' = f(x) + g(x) u + w`` (or the env's ``disturbed_dynamics``
``f_w(x) + g_w(x) u`` where w enters the input matrix) and barriers
``h_j(x) >= 0`` with linear class-K gains, each barrier gives one row
``a_j . u + b_j >= 0`` (paper eqs. cbfeqt and minimaxcbf; the HOCBF
definition of Xiao and Belta for relative degree 2):

- r = 1: ``H = dh/dx (f + g u + w) + k1 h``
  -> ``a = dh/dx g``, ``b = dh/dx (f + w) + k1 h``.
- r = 2: ``psi1 = dh/dx (f + w) + k1 h``, ``H = dpsi1/dx (f + g u + w) + k2 psi1``
  -> ``a = dpsi1/dx g``, ``b = dpsi1/dx (f + w) + k2 psi1``.

The disturbance w is a constant parameter over an episode, so it has no time
derivative in psi1's derivative. All Lie derivatives come from ``jax.jacfwd``
of the env's own ``barriers`` and ``dynamics``: nothing is hand-coded per env.
These rows hold the continuous-time condition at the sampling instant only;
``dsrl_jax.rows.sampled`` has the rows of the sampled plant.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def split_kappa(kappa) -> tuple[jax.Array, jax.Array]:
    """``(k1, k2)`` from a scalar (k1 = k2) or a pair of class-K gains."""
    if isinstance(kappa, (tuple, list)):
        if len(kappa) != 2:
            raise ValueError(f"kappa must be a scalar or a pair (k1, k2), got {kappa!r}")
        _check_positive(kappa)
        return jnp.asarray(kappa[0]), jnp.asarray(kappa[1])
    _check_positive(kappa)
    kappa = jnp.asarray(kappa)
    if kappa.shape == (2,):
        return kappa[0], kappa[1]
    if kappa.shape != ():
        raise ValueError(f"kappa must be a scalar or a pair (k1, k2), got shape {kappa.shape}")
    return kappa, kappa


def _check_positive(kappa) -> None:
    """A class-K gain must be > 0 (a gain <= 0 lets h decay past 0); traced
    gains cannot be checked here and are the caller's responsibility."""
    try:
        values = [float(k) for k in jnp.ravel(jnp.asarray(kappa))]
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError, TypeError):
        return
    if not all(k > 0 for k in values):  # also catches NaN
        raise ValueError(f"kappa must be > 0, got {kappa!r}")


def first_order_terms(env, x: jax.Array, omega: jax.Array, k1) -> jax.Array:
    """``psi1(x) = dh/dx (f(x) + w) + k1 h(x)`` for every barrier, shape (k,)."""
    drift, _ = env.disturbed_dynamics(x, omega)
    h, lie = jax.jvp(env.barriers, (x,), (drift,))
    return lie + k1 * h


def continuous_rows(env, x, omega, kappa) -> tuple[jax.Array, jax.Array]:
    """The continuous-time CBF/HOCBF rows of the module docstring (no margin)."""
    degrees = tuple(env.relative_degrees)
    if not degrees or any(r not in (1, 2) for r in degrees):
        raise ValueError(f"need one relative degree (1 or 2) per barrier, got {degrees}")
    k1, k2 = split_kappa(kappa)
    drift, g = env.disturbed_dynamics(x, omega)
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
