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
* k = 2..4 on m <= 4: active sets enumerated in closed form (`_qp_enum`),
  in tiers that each run only on the instances the earlier ones left
  (`_when_any`): no active row (the clip), the most violated row alone
  (`_qp_one`), two or more, the infeasible ones, another row alone; an
  instance whose best candidate no tier certifies goes to the next item
  (`_solve_rows`).
* k >= 2 otherwise: the Goldfarb-Idnani dual active-set method on rows and bounds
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
the box face maximising a·u, for k >= 2 s* comes from enumerating its dual
(`_qp_enum.least_slack`) or from Wolfe's finite nearest-point method, and u
from a second projection onto box ∩ {A u + b + s* >= 0}. `info.feasible` is then False.

Failing closed (docs/qp.md): `info.feasible` is True only for well-posed
data (every entry finite, lo <= hi), a feasible method result, and a check
of every row at the returned u (`CERT_EPS`). For ill-posed data
`info.violation` is +inf and the action comes from the fallback data: a row
with a non-finite entry is dropped, a coordinate with lo_i > hi_i is fixed at
the midpoint, one with a non-finite bound at the other bound (or 0), and a
non-finite u_ref_i is moved to the middle of its interval. k = 0 clips, k = 1
takes the box point that maximises the finite row's margin, k >= 2 projects;
u is finite and inside every finite, non-empty [lo_i, hi_i]. Rows are scaled
by powers of two from their largest entry before anything squares them,
which is exact, so rows of any finite scale are solved alike; multipliers,
slack and violation are reported for the rows as given.

Derivatives (forward and reverse, every argument) come from a `custom_jvp`
on the KKT system of the active pattern: rows with λ_j > 0 and coordinates
whose u_ref + A^T λ lies on or beyond a bound. Inactive and weakly active rows
(λ_j = 0) and clamped coordinates are dropped; dependent active rows use the
minimum-norm multiplier tangent. In the infeasible case s* is held fixed.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dsrl_jax import _qp_dual, _qp_enum, _qp_kkt, _qp_one, _when_any

__all__ = ["QPInfo", "solve"]

MAX_ROWS = 8
MAX_DIM = 8
# A satisfied row farther than FAR max|u_ref, lo, hi| from the origin is
# dropped before the k >= 2 data scale is taken (see `_solve_rows`).
FAR = 1024
# The feasibility certificate: feasible requires a_j u + b_j >= -CERT_EPS eps
# (|a_j|_1 sigma + |b_j|) for every row (see `solve`).
CERT_EPS = 2048
# An enumerated candidate is accepted when its KKT residual (row violation,
# negative multiplier, bound violation, in units of the unit-scale data) is
# at most ENUM_EPS eps: twice the active-set method's 32 eps acceptance, so
# that the answers it accepts are as accurate (see `_solve_rows`).
ENUM_EPS = 64


class QPInfo(NamedTuple):
    """Diagnostics of a projection.

    Attributes:
        active: (k,) bool, row j has a positive multiplier at the solution.
        feasible: () bool, the data is well posed, the box meets all rows and
            every row holds at u (module docstring).
        violation: () total squared row violation at u (0 when feasible,
            +inf when the data is ill posed).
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


def _all_last(x: jax.Array) -> jax.Array:
    return _qp_kkt.fold(jnp.logical_and, x, True)


class _Scaled(NamedTuple):
    """The k >= 2 data in the units the methods work in (`_scale_rows`)."""

    A: jax.Array      # rows with far satisfied rows dropped (scaled rows' units)
    b: jax.Array
    An: jax.Array     # unit rows (zero rows zero)
    bn: jax.Array     # their offsets over sigma
    inv_n: jax.Array  # 1 / |a_j| (a zero row: its scale)
    sigma: jax.Array  # the data scale
    A_w: jax.Array    # rows weighed as the least squares weighs them
    b_w: jax.Array
    inv_w: jax.Array
    x0: jax.Array     # u_ref, lo, hi over sigma
    lon: jax.Array
    hin: jax.Array


def _scale_rows(u_ref, A, b, lo, hi, e_row) -> _Scaled:
    """Unit rows and unit-scale data for the k >= 2 methods (`_solve_rows`)."""
    k, m = A.shape
    dt = u_ref.dtype
    # The norms come from each a_j scaled once more to max-abs ~1, so that
    # their squares stay normal even where a_j is small next to b_j.
    e_a = _qp_kkt.binade(jnp.max(jnp.abs(A), axis=1))
    A_hat = A * _qp_kkt.pow2(-e_a, dt)[:, None]
    n_hat = jnp.linalg.norm(A_hat, axis=1)
    nz = n_hat > 0
    inv_hat = jnp.where(nz, 1.0 / jnp.where(nz, n_hat, 1.0), 1.0)
    # inv_n normalises a row to unit length; a zero row keeps its raw b
    # (2^e_row b) as its scale, which is what the raw rows give.
    inv_n = jnp.where(nz, inv_hat * _qp_kkt.pow2(-e_a, dt), _qp_kkt.pow2(e_row, dt))
    b_dist = jnp.where(nz, (b * _qp_kkt.pow2(-e_a, dt)) * inv_hat, b * inv_n)
    # A row farther than FAR max|u_ref, lo, hi| from the origin (|b_j|/|a_j|)
    # with b_j > 0 holds on the ball of radius 3 sqrt(m) max|u_ref, lo, hi|,
    # which holds the box and every Goldfarb-Idnani iterate of a feasible
    # problem: it constrains nothing, and is dropped so that its distance
    # does not enter sigma. (In sigma the 32 eps tolerances would be
    # absolute in its units: a satisfied row at distance 1e7 made float32
    # accept any violation of the others.) Nearer rows stay in sigma, as
    # they always have, so the tolerances are at most FAR times looser.
    base = jnp.max(jnp.abs(jnp.concatenate([u_ref, lo, hi])))
    keep = ~((jnp.abs(b_dist) > FAR * base) & (b > 0))
    A, b = jnp.where(keep[:, None], A, 0.0), jnp.where(keep, b, 0.0)
    b_dist = jnp.where(keep, b_dist, 0.0)
    # The data's scale includes each row's distance from the origin, |b_j|/|a_j|:
    # with u_ref = lo = hi = 0 alone it fell to `tiny` and b / sigma overflowed.
    sigma = jnp.maximum(jnp.maximum(base, jnp.max(jnp.abs(b_dist))), jnp.finfo(dt).tiny)
    # Unit rows and unit-size data make the method's tolerances meaningful.
    An, bn = jnp.where(keep[:, None], A_hat * inv_hat[:, None], 0.0), b_dist / sigma
    # The least-squares slack weighs the rows in their raw units, so it gets
    # the raw rows times one common power of two 2^-E: E = 0 while the largest
    # row's binade lies within 1/3 of the exponent range (then these are the
    # raw rows), else E brings it to that edge, where the squares of Wolfe's
    # method cannot overflow. Rows more than that range below the largest
    # weigh ~0 in the least squares either way.
    lim = (jnp.finfo(dt).maxexp - 1) // 3
    e_max = jnp.max(jnp.where(jnp.any(A != 0, axis=1) | (b != 0), e_row, -lim))
    e_common = e_max - jnp.clip(e_max, -lim, lim)
    e_w = jnp.clip(e_row - e_common, 2 - jnp.finfo(dt).maxexp, jnp.finfo(dt).maxexp - 2)
    w, inv_w = _qp_kkt.pow2(e_w, dt), _qp_kkt.pow2(-e_w, dt)
    A_w, b_w = A * w[:, None], b * w
    # XLA fuses elementwise producers into a small dot and then reduces it in
    # another order; the barrier keeps the kernels below fed by materialised
    # arrays, as the raw rows were, so that they round as they did.
    A, b, An, bn, inv_n, sigma, A_w, b_w = jax.lax.optimization_barrier(
        (A, b, An, bn, inv_n, sigma, A_w, b_w))
    return _Scaled(A, b, An, bn, inv_n, sigma, A_w, b_w, inv_w, u_ref / sigma, lo / sigma,
                   hi / sigma)


def _active_set_rows(u_ref, A, b, lo, hi, e_row):
    """k >= 2 by the Goldfarb-Idnani and Wolfe methods (`_qp_dual`), then a polish.

    The general path (any k, m) and the fallback of the enumeration for
    instances whose best candidate it cannot certify. Arguments and results
    as `_solve_rows`.
    """
    k, m = A.shape
    dt = u_ref.dtype
    z = _scale_rows(u_ref, A, b, lo, hi, e_row)
    A, b, An, bn, inv_n, sigma, A_w, b_w, inv_w, x0, lon, hin = z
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
        # Least squares of the common-scaled rows (not the unit ones): s is in
        # units of sigma and rescaled per row for the unit-row projection.
        s_w = _qp_dual.min_norm_slack(A_w, b_w / sigma, lon, hin, run2, 8 * (k + m) + 16)
        s = jnp.where(run2, s_w * inv_w, s)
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
    return u, lam, feasible, slack, sigma


# The enumeration's tiers (`_solve_rows`). Each takes the box and the scaled
# data (`_Scaled`'s fields, computed once per instance) of the instances it is
# given and returns (u, lam, feasible, slack, certified): the first four as
# `_solve_rows`, and whether its best candidate's KKT residual is within
# ENUM_EPS eps (else a later tier answers).

def _enumerated(project, lo, hi, *scaled):
    """A tier of feasible candidates: `_qp_enum.project_worst_row`, `project_few` or
    `project_table`."""
    z = _Scaled(*scaled)
    x, lam_n, res = project(z.x0, z.An, z.bn, z.lon, z.hin)
    certified = res <= ENUM_EPS * jnp.finfo(x.dtype).eps
    return (jnp.clip(x * z.sigma, lo, hi), lam_n * z.sigma * z.inv_n, certified,
            jnp.zeros_like(z.b), certified)


# Module-level partials: `_when_any` keys its batching rule on the function.
_worst_row = functools.partial(_enumerated, _qp_enum.project_worst_row)
_few_rows = functools.partial(_enumerated, _qp_enum.project_few)
_table_rows = functools.partial(_enumerated, _qp_enum.project_table)


def _infeasible_rows(lo, hi, *scaled):
    """Where no projection candidate is feasible: the least-squares slack s*,
    then the projection onto the slackened rows, both enumerated.

    The slackened rows (s*_j > 0) are tight at every least-violation point,
    so the second projection is onto a face of zero width. Where rows are
    nearly opposite it meets them at a small angle, and the residual that
    the exact answer has once rounded grows with the conditioning: eps
    cond(A_SF) from s* itself (`_qp_enum.least_slack_conditioned`), eps
    cond(A_RF) from the candidate's solve (`_qp_enum.project_conditioned`),
    eps |lam|_1 from its multipliers and the clamped coordinates' sign test
    (lam grows as 1 / the angle). So an infeasible instance's candidate is
    accepted within ENUM_EPS eps (1 + cond(A_SF) + cond(A_RF) + |lam|_1);
    the active-set method meets the same conditioning (docs/qp.md, tier 3).
    """
    z = _Scaled(*scaled)
    dt = z.x0.dtype
    tol = ENUM_EPS * jnp.finfo(dt).eps
    s_w, res_s, cond_s = _qp_enum.least_slack_conditioned(z.A_w, z.b_w / z.sigma, z.lon, z.hin)
    s = s_w * z.inv_w
    s_rel = s * z.inv_n
    x, lam_n, res, cond = _qp_enum.project_conditioned(z.x0, z.An, z.bn + s_rel, z.lon, z.hin)
    feasible = jnp.max(s_rel) <= 64 * jnp.finfo(dt).eps
    # A feasible instance (s* = 0: a box vertex meets the rows) keeps the
    # absolute tolerance, which its feasibility certificate assumes.
    rounding = jnp.where(feasible, 1.0, 1.0 + cond_s + cond + jnp.sum(jnp.abs(lam_n)))
    return (jnp.clip(x * z.sigma, lo, hi), lam_n * z.sigma * z.inv_n, feasible, s * z.sigma,
            (res_s <= tol) & (res <= tol * rounding))


# The tiers after the clip, in order, and how each runs: on every instance
# (None: the worst row's closed form answers most instances a shield meets
# that the clip does not, and there gathering them would cost more than it
# saves), or only on the instances the earlier ones left, gathered by
# `_when_any` in large chunks ("bulk") or small ones. The other rows alone
# come last: the infeasible tier also answers a feasible instance whose box
# has a feasible vertex (its slack is then 0 and it projects on every
# candidate), so the few that remain run in small chunks instead of k closed
# forms on every instance the table left (most of them infeasible).
_TIERS = ((_worst_row, None), (_table_rows, "bulk"), (_infeasible_rows, "bulk"),
          (_few_rows, "small"))


def _solve_rows(u_ref, A, b, lo, hi, e_row):
    """k >= 2 forward pass on rows scaled by powers of two.

    A, b are the raw rows times 2^-e_row (max-abs in [1/2, 1) per row, zero
    rows zero). Multiplying a row by a power of two changes no rounding, so
    every quantity below equals the one computed from the raw rows, only
    without their overflow and underflow.

    Shapes that `_qp_enum` covers are solved in tiers, each accepting an
    instance only where its best candidate's KKT residual is within
    ENUM_EPS eps of the unit-scale data, and each later tier run only on the
    instances the earlier ones left (`_when_any`), so a batch pays for the
    tiers its instances need:

    0. no active row: the clip of u_ref, where it satisfies every row;
    1. one active row, the one the clip violates most: its closed form
       (`_worst_row`, run on every instance);
    2. two or more active rows: the enumeration's table (`_table_rows`);
    3. no feasible candidate: the least-squares slack and the projection
       onto the slackened rows, enumerated (`_infeasible_rows`; it also
       answers a feasible instance with a feasible box vertex);
    4. one active row that is not the most violated: each row alone, in
       closed form (`_few_rows`);
    5. a residual that rounding keeps above the tolerance: the active-set
       method (`_active_set_rows`).

    Other shapes go to the active-set method directly.

    Returns:
        (u, lam, feasible, slack, sigma): lam and slack in the scaled rows'
        units, sigma the data scale the tolerances are relative to.
    """
    k, m = A.shape
    if not _qp_enum.supported(k, m):
        return _active_set_rows(u_ref, A, b, lo, hi, e_row)
    dt = u_ref.dtype
    z = _scale_rows(u_ref, A, b, lo, hi, e_row)
    # Tier 0, no active row: the clip of u_ref, where it satisfies every row
    # (most states of a shield, where no barrier is near).
    done = jnp.max(-(z.An @ jnp.clip(z.x0, z.lon, z.hin) + z.bn)) <= ENUM_EPS * jnp.finfo(dt).eps
    out = (jnp.clip(u_ref, lo, hi), jnp.zeros(k, dt), done, jnp.zeros(k, dt))
    # Flat tiers, not nested ones: a `when_any` inside another's loop body
    # cost 9x its work even when it ran nothing.
    data = (lo, hi, *z)
    for tier, gathered in _TIERS:
        new = (tier(*data) if gathered is None
               else _when_any.when_any(tier, ~done, *data, bulk=gathered == "bulk"))
        out = tuple(jnp.where(done, o, n) for o, n in zip(out, new[:4], strict=True))
        done = done | new[4]
    last = _when_any.when_any(_active_set_rows, ~done, u_ref, A, b, lo, hi, e_row)
    out = tuple(jnp.where(done, o, n) for o, n in zip(out, last[:4], strict=True))
    return out + (z.sigma,)


@jax.custom_jvp
def _attach(u_ref, A, b, lo, hi, u, lam, c):
    """Identity on (u, lam); its JVP is the active-pattern KKT derivative.

    c (k,) are the rows' powers of two (`_qp_kkt.row_scale`), held fixed.
    """
    return u, lam


@_attach.defjvp
def _attach_jvp(primals, tangents):
    du, dlam = _qp_kkt.pattern_jvp(primals, tangents[:5])
    return primals[5:7], (du, dlam)


def solve(u_ref: jax.Array, A: jax.Array, b: jax.Array, lo: jax.Array,
          hi: jax.Array) -> tuple[jax.Array, QPInfo]:
    """Projects u_ref onto {u : lo <= u <= hi, A u + b >= 0}.

    Args:
        u_ref: (m,) reference action.
        A: (k, m) row normals, k static in 0..8.
        b: (k,) offsets.
        lo, hi: (m,) bounds; finite with lo <= hi for a well-posed problem.

    Returns:
        (u, info): the projection (or least-violation action) and `QPInfo`.
        The dtype follows the inputs (float32 or float64). Ill-posed data
        (a non-finite entry, some lo_i > hi_i) gives info.feasible = False,
        info.violation = +inf and the fallback action of the module
        docstring: always finite, inside [lo, hi] where that is finite and
        non-empty.

    Raises:
        ValueError: at trace time, when shapes do not fit together.
    """
    dt = jnp.result_type(u_ref, A, b, lo, hi)
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.result_type(float)
    u_ref, A, b, lo, hi = (jnp.asarray(x, dt) for x in (u_ref, A, b, lo, hi))
    _check(u_ref, A, b, lo, hi)
    return _solve(u_ref, A, b, lo, hi)


# One trace per argument shape and dtype: a training episode calls the shield
# in several places (the step, both losses, the evaluation, the ascent) with
# the same per-instance shapes, and jit's trace cache (and the cached batching
# and JVP rules of the traced program) shares one jaxpr between them.
@jax.jit
def _solve(u_ref, A, b, lo, hi):
    dt = u_ref.dtype
    k = A.shape[0]
    sg = jax.lax.stop_gradient
    fin = jnp.isfinite
    coord_ok = fin(lo) & fin(hi) & (lo <= hi)
    row_ok = _all_last(fin(A)) & fin(b)
    well_posed = _all_last(coord_ok & fin(u_ref)) & _all_last(row_ok)
    # The fallback problem: ill-posed parts replaced by finite values (and
    # well-posed data returned by the `where`s unchanged, bit for bit).
    point = jnp.where(fin(lo) & fin(hi), 0.5 * lo + 0.5 * hi,
                      jnp.where(fin(lo), lo, jnp.where(fin(hi), hi, 0.0)))
    lo_c, hi_c = jnp.where(coord_ok, lo, point), jnp.where(coord_ok, hi, point)
    u_c = jnp.where(fin(u_ref), u_ref, 0.5 * lo_c + 0.5 * hi_c)
    A_c, b_c = jnp.where(row_ok[:, None], A, 0.0), jnp.where(row_ok, b, 0.0)
    fold = _qp_kkt.fold
    size = jnp.maximum(jnp.abs(u_c), jnp.maximum(jnp.abs(lo_c), jnp.abs(hi_c)))
    scale = fold(jnp.maximum, size, 0.0)
    if k <= 1:
        # k = 0, 1 (the hot path) run on the data as given, and where it is
        # ill posed their answer is replaced by the fallback action: no
        # per-entry select enters the closed form's loops (each costs a
        # kernel or a repeat for every one of its 2m breakpoints). The closed
        # form scales its one row itself.
        p = [sg(x) for x in (u_ref, A, b, lo, hi)]
        if k == 0:
            u0, lam0 = jnp.clip(p[0], p[3], p[4]), jnp.zeros((0,), dt)
            feasible = jnp.ones((), bool)
            u_fb = jnp.clip(u_c, lo_c, hi_c)
            c_row = jnp.ones((0,), dt)
        else:
            c_row = _qp_kkt.row_scale(p[1])
            u0, l0, feasible = _qp_one.solve_one(p[0], p[1][0], p[2][0], p[3], p[4], c_row[0])
            lam0 = l0[None]
            # The k = 1 fallback action: the point of the fallback box that
            # maximises the row's margin a.u + b (its least-violation action,
            # nearest clip(u_ref) among those), or clip(u_ref) if the row is
            # not finite -- the safest action the finite data allows.
            a_c = A_c[0]
            u_fb = jnp.where(a_c > 0, hi_c, jnp.where(a_c < 0, lo_c,
                                                      jnp.clip(u_c, lo_c, hi_c)))
        rows_p = p[1:3]
    else:
        # Each row is solved as 2^-e_j (a_j, b_j), max-abs in [1/2, 1): a
        # power of two changes no rounding, so well-scaled rows give the raw
        # rows' answer bit for bit, and rows near the ends of the exponent
        # range neither overflow nor underflow when squared. The fallback
        # problem is solved like any other.
        e_row = _qp_kkt.binade(sg(jnp.max(jnp.abs(jnp.concatenate([A_c, b_c[:, None]], axis=1)),
                                          axis=1)))
        c_row, inv_c = _qp_kkt.pow2(-e_row, dt), _qp_kkt.pow2(e_row, dt)
        A_s, b_s = A_c * c_row[:, None], b_c * c_row
        # Materialised (see `_solve_rows`): the kernels then round as on raw rows.
        p = list(jax.lax.optimization_barrier(tuple(sg(x) for x in (u_c, A_s, b_s, lo_c, hi_c))))
        u0, lam0, feasible, slack_s, scale = _solve_rows(*p, e_row)
        rows_p = p[1:3]
    # Fail closed: a claim of feasibility must survive a check of every row
    # at the returned u. The check's CERT_EPS eps (|a_j|_1 sigma + |b_j|) is
    # above what the methods accept -- k = 1 is exact to (m + 1) eps of that
    # quantity; k >= 2 accepts 32 eps sigma |a_j| at the active-set iterate,
    # then clips it (adding up to sqrt(m) times that) and keeps the polish
    # within 4x + 64 eps sigma of it, below 1100 eps sigma |a_j|_1 for
    # m <= 8 -- plus the rounding of the check itself, (m + 1) eps of the
    # same quantity. sigma is max|u_ref, lo, hi| for k = 1 and
    # `_solve_rows`' data scale for k >= 2; the check runs on the rows the
    # method solved (raw for k = 1, scaled for k >= 2). Non-finite entries of
    # the result (no path is known to give one from finite data; this is the
    # last guard) are replaced by those of clip(u_ref), multipliers by 0,
    # before the derivative rule sees them.
    r_s = rows_p[0] @ u0 + rows_p[1]
    u_ok, lam_ok = fin(u0), fin(lam0)
    finite = _all_last(u_ok) & _all_last(lam_ok)
    tau = CERT_EPS * jnp.finfo(dt).eps * (fold(jnp.add, jnp.abs(rows_p[0]), 0.0) * scale
                                          + jnp.abs(rows_p[1]))
    ok = well_posed & finite
    feasible = feasible & _all_last(r_s >= -tau) & ok
    box_c = jnp.clip(u_c, lo_c, hi_c)
    lam0 = jnp.where(lam_ok, lam0, 0.0)
    if k >= 2:
        u0, lam0 = jnp.where(u_ok, u0, box_c), lam0 * c_row
        u, lam = _attach(u_c, A_c, b_c, lo_c, hi_c, u0, lam0, sg(c_row))
    else:
        # The derivative rule runs on the data as given (no select in its
        # loops either); it meets no non-finite number (`_qp_kkt.pattern_jvp`),
        # and the fallback's derivative is 0.
        u, lam = _attach(u_ref, A, b, lo, hi, jnp.where(u_ok, u0, 0.0), lam0, sg(c_row))
        u = jnp.where(well_posed, jnp.where(u_ok, u, box_c), sg(u_fb))
        lam = jnp.where(well_posed, lam, 0.0)
    # Row quantities in the raw rows' units; they overflow to inf beyond the
    # range whose squares are finite (rows of ~1e19 and more in float32).
    r = r_s if k <= 1 else r_s * inv_c
    if k == 1:
        slack = jnp.where(feasible | ~ok, 0.0, jnp.maximum(0.0, -r))
    elif k >= 2:
        slack = jnp.where(finite, slack_s * inv_c, 0.0)
    else:
        slack = jnp.zeros((0,), dt)
    viol = jnp.sum(jnp.square(jnp.maximum(0.0, -r)))
    info = QPInfo(active=lam > 0, feasible=feasible,
                  violation=jnp.where(feasible, jnp.zeros((), dt),
                                      jnp.where(ok, viol, jnp.inf)),
                  multipliers=lam, slack=slack)
    return u, info
