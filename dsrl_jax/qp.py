"""Exact Euclidean projection onto a box intersected with a few halfspaces.

`solve(u_ref, A, b, lo, hi)` returns the minimiser of ||u - u_ref||^2 subject
to lo <= u <= hi and A u + b >= 0 (k rows, k in 0..8; m in 1..8), together
with a `QPInfo`. It is exact -- a finite method followed by an exact linear
solve on the identified active pattern; tolerances only guard the finite
methods against rounding, they do not stop a convergent iteration early:

* k = 0: u = clip(u_ref, lo, hi).
* k = 1 (the hot path): the 1-D dual is solved in closed form from the 2m
  breakpoints of the piecewise-linear g(λ) = a·clip(u_ref + λa) + b
  (`_qp_one`), with no loop, so jit(vmap) costs no more than the worst case.
* k >= 2: the Goldfarb-Idnani dual active-set method on rows and bounds
  together (`_qp_dual`). Each full step strictly increases the dual
  objective, so no active set repeats: the method is finite, and at most
  (k + 2m) constraints can be added or dropped between repeats of a
  strictly larger objective. The final multipliers are recomputed by one
  pseudo-inverse (SVD) solve of the reduced KKT system of the active
  pattern; where that pattern's rows are dependent on its free coordinates
  and the solve satisfies the rows worse than the active-set iterate, the
  iterate (and its multipliers) is kept instead.

Infeasible problems (box ∩ rows empty) return the least-violation action:
the exact minimiser over the box of sum_j max(0, -(a_j u + b_j))^2, ties
broken by distance to u_ref. Its slack s* is unique; for k = 1 the answer is
the box face maximising a·u, for k >= 2 s* comes from Wolfe's finite
nearest-point method and u from a second projection onto
box ∩ {A u + b + s* >= 0}. `info.feasible` is then False.

Derivatives (forward and reverse, every argument) come from a `custom_jvp`
on the KKT system of the active pattern: rows with λ_j > 0 and coordinates
whose u_ref + A^T λ lies on or beyond a bound. Inactive and weakly active rows
(λ_j = 0) and clamped coordinates are dropped; dependent active rows use the
minimum-norm multiplier tangent. In the infeasible case s* is held fixed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dsrl_jax import _qp_dual, _qp_kkt, _qp_one

__all__ = ["QPInfo", "solve"]

MAX_ROWS = 8
MAX_DIM = 8


class QPInfo(NamedTuple):
    """Diagnostics of a projection.

    Attributes:
        active: (k,) bool, row j has a positive multiplier at the solution.
        feasible: () bool, the box meets all rows.
        violation: () total squared row violation at u (0 when feasible).
        multipliers: (k,) row multipliers λ >= 0 (u = clip(u_ref + A^T λ)).
        slack: (k,) least-squares slack s* added to b (0 when feasible).
    """

    active: jax.Array
    feasible: jax.Array
    violation: jax.Array
    multipliers: jax.Array
    slack: jax.Array


def _check(u_ref, A, b, lo, hi):
    if u_ref.ndim != 1:
        raise ValueError(f"u_ref must have shape (m,), got {u_ref.shape}; vmap over batches")
    m = u_ref.shape[0]
    if not 1 <= m <= MAX_DIM:
        raise ValueError(f"u_ref must have 1 <= m <= {MAX_DIM} entries, got m={m}")
    if A.ndim != 2 or A.shape[1] != m:
        raise ValueError(f"A must have shape (k, m) = (k, {m}), got {A.shape}")
    k = A.shape[0]
    if k > MAX_ROWS:
        raise ValueError(f"A must have at most {MAX_ROWS} rows, got k={k}")
    for name, x, shape in (("b", b, (k,)), ("lo", lo, (m,)), ("hi", hi, (m,))):
        if x.shape != shape:
            raise ValueError(f"{name} must have shape {shape} (k={k}, m={m}), got {x.shape}")
    return k, m


def _solve_rows(u_ref, A, b, lo, hi):
    """k >= 2 forward pass: (u, lam, feasible, slack) in original units."""
    k, m = A.shape
    dt = u_ref.dtype
    norms = jnp.linalg.norm(A, axis=1)
    nz = norms > 0
    inv_n = jnp.where(nz, 1.0 / jnp.where(nz, norms, 1.0), 1.0)
    # The data's scale includes each row's distance from the origin, |b_j|/|a_j|:
    # with u_ref = lo = hi = 0 alone it fell to `tiny` and b / sigma overflowed.
    sigma = jnp.maximum(jnp.max(jnp.abs(jnp.concatenate([u_ref, lo, hi, b * inv_n]))),
                        jnp.finfo(dt).tiny)
    # Unit rows and unit-size data make the method's tolerances meaningful.
    An, bn = A * inv_n[:, None], b * inv_n / sigma
    x0, lon, hin = u_ref / sigma, lo / sigma, hi / sigma
    eye = jnp.eye(m, dtype=dt)
    C = jnp.concatenate([An, eye, -eye])
    steps = 4 * (k + 2 * m) + 8

    tol = 64 * jnp.finfo(dt).eps
    # The tie-break set box ∩ {A u + b + s* >= 0} is a thin face. It is not
    # relaxed: the active-set method already accepts violations below 32 eps,
    # which covers the error of s*; relaxing it by 1024 eps moved the float32
    # answer along near-opposite rows by up to 0.1.
    d_box = jnp.concatenate([-lon, hin])

    def phase(carry, second):
        # Phase 0 projects; phase 1 (only if phase 0 found the rows
        # infeasible) computes s* and projects onto the slackened rows. A scan
        # of length 2 traces each kernel once.
        W_prev, x_prev, lam_prev, infeas, s = carry
        run2 = second & infeas
        # Least squares of the raw rows (not the unit ones): s is in units of
        # sigma and rescaled per row for the unit-row projection below.
        s = jnp.where(run2, _qp_dual.min_norm_slack(A, b / sigma, lon, hin, run2,
                                                    8 * (k + m) + 16), s)
        s_rel = jnp.where(run2, s * inv_n, 0.0)
        d = jnp.concatenate([bn + s_rel, d_box])
        x, W, lam_all, bad = _qp_dual.goldfarb_idnani(x0, C, d, ~second | infeas, steps)
        new = ~second | infeas
        W = jnp.where(new, W, W_prev)
        x = jnp.where(new, x, x_prev)
        lam_all = jnp.where(new, lam_all, lam_prev)
        return (W, x, lam_all, jnp.where(second, infeas, bad), s), None

    init = (jnp.zeros(k + 2 * m, bool), x0, jnp.zeros(k + 2 * m, dt), jnp.zeros((), bool),
            jnp.zeros(k, dt))
    # The second projection can stop "infeasible" on the slackened rows when
    # s* is a few eps too small (0.3-0.8% of infeasible instances). Its
    # iterate stays a fallback candidate: it is taken only if it violates the
    # rows less than the polish, and on the benchmark's degenerate k = 2, m = 3
    # data that choice is what keeps the worst error at 1.8e-4 (9.2e-4 without).
    (W, x, lam_all, infeas, s), _ = jax.lax.scan(phase, init, jnp.arange(2) > 0)
    feasible = ~infeas | (jnp.max(s * inv_n) <= tol)
    rows, clo, chi = W[:k], W[k:k + m], W[k + m:] & ~W[k:k + m]
    slack = jnp.where(infeas, s * sigma, 0.0)
    u, lam = _qp_kkt.polish(u_ref, A, b + slack, lo, hi, rows, ~(clo | chi), clo)
    # The polish is exact when the pattern's rows are independent on its free
    # coordinates. When they are not (two slackened rows fixing one free
    # coordinate), its least-squares multipliers can come out negative and
    # be clipped away; the active-set iterate itself is then the better
    # answer, so keep whichever of the two satisfies the rows better.
    u_gi = jnp.clip(x * sigma, lo, hi)
    lam_gi = lam_all[:k] * sigma * inv_n

    def row_error(v):
        return jnp.max(jnp.maximum(0.0, -(A @ v + b + slack)) * inv_n)

    # Written so that a non-finite polish also falls back (seen once in 3,000
    # vmapped float32 instances, on a nearly singular pattern, not unbatched).
    use_gi = ~(row_error(u) <= 4 * row_error(u_gi) + 64 * jnp.finfo(dt).eps * sigma)
    use_gi = use_gi & jnp.all(jnp.isfinite(u_gi)) & jnp.all(jnp.isfinite(lam_gi))
    u = jnp.where(use_gi, u_gi, u)
    lam = jnp.where(use_gi, lam_gi, lam)
    return u, lam, feasible, slack


@jax.custom_jvp
def _attach(u_ref, A, b, lo, hi, u, lam):
    """Identity on (u, lam); its JVP is the active-pattern KKT derivative."""
    return u, lam


@_attach.defjvp
def _attach_jvp(primals, tangents):
    du, dlam = _qp_kkt.pattern_jvp(primals, tangents[:5])
    return primals[5:], (du, dlam)


def solve(u_ref: jax.Array, A: jax.Array, b: jax.Array, lo: jax.Array,
          hi: jax.Array) -> tuple[jax.Array, QPInfo]:
    """Projects u_ref onto {u : lo <= u <= hi, A u + b >= 0}.

    Args:
        u_ref: (m,) reference action.
        A: (k, m) row normals, k static in 0..8.
        b: (k,) offsets.
        lo, hi: (m,) finite bounds with lo <= hi.

    Returns:
        (u, info): the projection (or least-violation action) and `QPInfo`.
        The dtype follows the inputs (float32 or float64).

    Raises:
        ValueError: at trace time, when shapes do not fit together.
    """
    dt = jnp.result_type(u_ref, A, b, lo, hi)
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.result_type(float)
    u_ref, A, b, lo, hi = (jnp.asarray(x, dt) for x in (u_ref, A, b, lo, hi))
    k, _ = _check(u_ref, A, b, lo, hi)
    sg = jax.lax.stop_gradient
    p = [sg(x) for x in (u_ref, A, b, lo, hi)]
    if k == 0:
        u0, lam0 = jnp.clip(p[0], p[3], p[4]), jnp.zeros((0,), dt)
        feasible, slack = jnp.ones((), bool), jnp.zeros((0,), dt)
    elif k == 1:
        u0, l0, feasible = _qp_one.solve_one(p[0], p[1][0], p[2][0], p[3], p[4])
        lam0 = l0[None]
        slack = jnp.where(feasible, 0.0, jnp.maximum(0.0, -(p[1] @ u0 + p[2])))
    else:
        u0, lam0, feasible, slack = _solve_rows(*p)
    u, lam = _attach(u_ref, A, b, lo, hi, u0, lam0)
    viol = jnp.sum(jnp.square(jnp.maximum(0.0, -(p[1] @ u0 + p[2]))))
    info = QPInfo(active=lam0 > 0, feasible=feasible,
                  violation=jnp.where(feasible, jnp.zeros((), dt), viol),
                  multipliers=lam, slack=slack)
    return u, info
