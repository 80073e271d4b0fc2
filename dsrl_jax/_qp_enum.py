"""Closed-form k >= 2 projection by enumerating active sets (private helpers of `dsrl_jax.qp`).

The projection of x0 onto box ∩ {A x + b >= 0} has a unique KKT point, and
among its multiplier vectors there is a vertex of their polyhedron: one whose
active constraints are linearly independent. So the solution is among the
*candidates*: a box pattern (each coordinate free, at lo or at hi) and a set
R of rows held tight with |R| <= #free, independent on the free
coordinates. Each candidate is one small linear solve -- Gram-Schmidt of
the rows of R on the free coordinates, written out in Python over the
<= 4 rows and <= 4 coordinates, every operation elementwise on an array
over the candidates -- and its KKT residual (row violation, negative
multiplier, a free coordinate outside its bounds, a clamped one whose
unconstrained value lies inside them) says whether it is the solution. The
candidate with the smallest residual is returned with that residual; the
caller accepts it only below a tolerance and otherwise falls back to the
active-set method. No loop, no data-dependent branch: jit(vmap) costs the
same for every instance.

The least-violation slack of an infeasible problem is enumerated the same
way on its dual, max over mu >= 0 of -|mu|^2/2 - mu.b - sum_i
max(g_i lo_i, g_i hi_i) with g = A^T mu, whose maximiser is the unique
slack s* = min_x |max(0, -(A x + b))|: a candidate is a box pattern
(g_i = 0 where free), a set S of violated rows (mu_j = 0 off S) with
A_SF of full column rank; x_F is the least-squares solution of the rows of
S on the free coordinates and mu_S = -(A x + b)_S.

Candidates with no row or one row have closed forms (`project_few`); the
tables hold the rest: for (k, m) = (2, 2), (3, 3), (4, 4), 1, 22 and 235
projection and 4, 54 and 480 slack candidates (plus the 2^m vertices).
`supported` bounds k and m, and with them the size of these programs.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import _qp_kkt, _qp_one

MAX_ROWS = 4
MAX_DIM = 4


@functools.cache
def candidates(k: int, m: int, slack: bool):
    """Static candidate table: (free (C, m), at_hi (C, m), rows (C, k)) bool arrays.

    Projection (slack False): 2 <= |rows| <= |free|. Slack (True): 1 <= |free| < |rows|.
    Ordered by the number of active constraints, so that among exact ties
    (degenerate data) the candidate with fewest wins.
    """
    out = []
    for pattern in itertools.product((0, 1, 2), repeat=m):  # lo, hi, free
        free = np.array([p == 2 for p in pattern], bool)
        at_hi = np.array([p == 1 for p in pattern], bool)
        for sel in itertools.product((False, True), repeat=k):
            rows = np.array(sel, bool)
            # A projection candidate with fewer than two rows is one of the
            # closed forms of `project` (the clip, or one row by `_qp_one`).
            # A slack candidate without free coordinates is a vertex, whose
            # violated rows are implied: `least_slack` takes the 2^m vertices
            # in closed form. One with as many free coordinates as violated
            # rows solves those rows exactly (mu = 0): it can be the answer
            # only of a feasible problem, which `least_slack` is not asked.
            if (1 <= free.sum() < rows.sum()) if slack else (2 <= rows.sum() <= free.sum()):
                size = rows.sum() + (m - free.sum())
                out.append((size, free, at_hi, rows))
    out.sort(key=lambda c: c[0])
    return tuple(np.array([c[i] for c in out]) for i in (1, 2, 3))


def supported(k: int, m: int) -> bool:
    """Whether (k, m) is enumerated (else the active-set method solves it).

    Up to 4 rows and 4 coordinates: (4, 4) has 576 projection and 1,296
    slack candidates, and the tables grow as 3^m 2^k; beyond that the
    active-set method is cheaper than the enumeration.
    """
    return 2 <= k <= MAX_ROWS and m <= MAX_DIM


def _dot(x, y):
    return sum(a * b for a, b in zip(x, y, strict=True))


def _masks(k: int, m: int, slack: bool):
    """`candidates` as per-coordinate and per-row masks over the candidates."""
    free, at_hi, rows = candidates(k, m, slack)
    return ([jnp.asarray(free[:, i]) for i in range(m)],
            [jnp.asarray(at_hi[:, i]) for i in range(m)],
            [jnp.asarray(rows[:, j]) for j in range(k)])


def _gram_schmidt(vectors, used, floors):
    """Modified Gram-Schmidt of the `used` vectors, elementwise over candidates.

    Args:
        vectors: list of vectors, each a list of arrays (its entries; unused
            vectors may be anything, they are masked out).
        used: one bool array per vector.
        floors: one array per vector: a remaining norm at or below it makes
            the vector dependent on the earlier ones.

    Returns:
        (q, T, independent): orthonormal q_j (zero where unused or
        dependent); T[j][i] = q_i . v_j for i < j and T[j][j] the remaining
        norm (1 where unused or dependent), so that v_j = sum_i T[j][i] q_i;
        and whether every used vector was independent.
    """
    q, T = [], [[None] * len(vectors) for _ in vectors]
    independent = jnp.ones(used[0].shape, bool)
    for j, v in enumerate(vectors):
        for i in range(j):
            T[j][i] = _dot(q[i], v)
            v = [vt - T[j][i] * qt for vt, qt in zip(v, q[i], strict=True)]
        norm = jnp.sqrt(_dot(v, v))
        ok = norm > floors[j]
        independent = independent & (ok | ~used[j])
        T[j][j] = jnp.where(used[j] & ok, norm, 1.0)
        inv = jnp.where(used[j] & ok, 1.0 / T[j][j], 0.0)
        q.append([vt * inv for vt in v])
    return q, T, independent


def project(x0, A, b, lo, hi):
    """Projection of x0 onto {lo <= x <= hi, A x + b >= 0}, rows unit or zero.

    Args:
        x0, lo, hi: (m,) data of unit scale; A (k, m), b (k,).

    Returns:
        (x, lam, residual): the best candidate, its multipliers (x =
        clip(x0 + A^T lam) at the solution) and its KKT residual in the
        data's units (0 at the exact solution, up to rounding).
    """
    return project_conditioned(x0, A, b, lo, hi)[:3]


def project_conditioned(x0, A, b, lo, hi):
    """`project`, and the condition of the best candidate's row set.

    Returns:
        (x, lam, residual, cond): as `project`, and 1 / the smallest
        Gram-Schmidt pivot of the candidate's rows on its free coordinates
        (rows unit, so >= 1; 1 for the closed forms), about cond(A_RF): the
        rounding of its row values grows with it.
    """
    few, table = project_few(x0, A, b, lo, hi), _table(x0, A, b, lo, hi)
    first = few[2] <= table[2]
    few = few + (jnp.ones((), x0.dtype),)
    return tuple(jnp.where(first, f, t) for f, t in zip(few, table, strict=True))


def project_worst_row(x0, A, b, lo, hi):
    """The one-row closed form for the row that clip(x0) violates most.

    Where a single row is active at the solution it is usually the one the
    clip of x0 violates most (unit rows: by the largest distance), and one
    closed form then answers it: a k-th of `project_few`'s work. Its residual
    is the other rows' violation; where it is not certified `project_few`
    tries every row.
    """
    k, _ = A.shape
    dt = x0.dtype
    gap = -(A @ jnp.clip(x0, lo, hi) + b)
    pick = jax.nn.one_hot(jnp.argmax(gap), k, dtype=dt)
    # A weighted sum, not a gather: exact (one weight is 1, the others 0).
    a, b_j = pick @ A, pick @ b
    x, lam, _ = _qp_one.solve_one(x0, a, b_j, lo, hi, _qp_kkt.row_scale(a[None])[0],
                                  far_when_unreached=True)
    return x, pick * lam, _single_row_residual(A, b, x)


def _single_row_residual(A, b, x):
    """The KKT residual of one-row closed forms (points x (..., m)): the rows'
    violation, as each is exact for its own row (a row that touches the box
    only on a face gets that face's point, `_qp_one`'s far_when_unreached)."""
    res = jnp.maximum(jnp.max(-(x @ A.T + b), axis=-1), 0.0)
    return jnp.where(jnp.isnan(res), jnp.inf, res)


def project_few(x0, A, b, lo, hi):
    """`project` over the candidates with fewer than two rows, in closed form.

    No row (the clip of x0) and each row alone (`_qp_one`, exact for its own
    problem, so its residual is the other rows' violation): k + 1 closed
    forms, which answer every instance with at most one active row.
    """
    k, _ = A.shape
    dt = x0.dtype
    c = _qp_kkt.row_scale(A)
    one = functools.partial(_qp_one.solve_one, far_when_unreached=True)
    singles = jax.vmap(one, in_axes=(None, 0, 0, None, None, 0))(x0, A, b, lo, hi, c)
    few = jnp.concatenate([jnp.clip(x0, lo, hi)[None], singles[0]])
    few_lam = jnp.concatenate([jnp.zeros((1, k), dt), jnp.diag(singles[1])])
    res = _single_row_residual(A, b, few)
    best = jnp.argmin(res)
    return few[best], few_lam[best], res[best]


def project_table(x0, A, b, lo, hi):
    """`project` over the candidates with two or more rows (`candidates`)."""
    return _table(x0, A, b, lo, hi)[:3]


def _table(x0, A, b, lo, hi):
    """`project_table`, and its best candidate's condition (`project_conditioned`)."""
    k, m = A.shape
    dt = x0.dtype
    F, H, R = _masks(k, m, False)
    a = [[A[j, i] for i in range(m)] for j in range(k)]
    # The fixed part of each candidate's point: x0 on free coordinates, the
    # bound elsewhere; then each row of R is made tight by a move in the span
    # of those rows restricted to the free coordinates.
    fixed = [jnp.where(F[i], x0[i], jnp.where(H[i], hi[i], lo[i])) for i in range(m)]
    r = [_dot(a[j], fixed) + b[j] for j in range(k)]
    # Gram-Schmidt: the rows of R on F are L Q, L lower triangular. A row
    # (nearly) in the span of the earlier ones makes a dependent set, which
    # some other candidate with independent rows replaces.
    rows = [[jnp.where(R[j] & F[i], a[j][i], 0.0) for i in range(m)] for j in range(k)]
    q, L, valid = _gram_schmidt(rows, R, [1024 * jnp.finfo(dt).eps] * k)
    y = []
    for j in range(k):
        acc = -r[j] - sum((L[j][i] * y[i] for i in range(j)), jnp.zeros((), dt))
        y.append(jnp.where(R[j], acc / L[j][j], 0.0))
    lam = [None] * k
    for j in reversed(range(k)):
        acc = y[j] - sum((L[t][j] * lam[t] for t in range(j + 1, k)), jnp.zeros((), dt))
        lam[j] = jnp.where(R[j], acc / L[j][j], 0.0)
    x = [fixed[i] + _dot([q[j][i] for j in range(k)], y) for i in range(m)]
    w = [x0[i] + _dot([a[j][i] for j in range(k)], lam) for i in range(m)]
    res = jnp.where(valid, jnp.zeros((), dt), jnp.inf)
    for j in range(k):
        res = jnp.maximum(res, -(_dot(a[j], x) + b[j]))
        res = jnp.maximum(res, -lam[j])
    for i in range(m):
        res = jnp.maximum(res, jnp.where(F[i], jnp.maximum(lo[i] - x[i], x[i] - hi[i]),
                                         jnp.where(H[i], hi[i] - w[i], w[i] - lo[i])))
    # NaN residuals (an overflowing candidate) never win.
    res = jnp.where(jnp.isnan(res), jnp.inf, res)
    best = jnp.argmin(res)
    pivot = functools.reduce(jnp.minimum, [L[j][j] for j in range(k)])
    return (jnp.stack(x, -1)[best], jnp.stack(lam, -1)[best], res[best],
            1.0 / jnp.maximum(pivot[best], jnp.finfo(dt).tiny))


def least_slack(A, b, lo, hi):
    """The least-squares slack and its residual (`least_slack_conditioned`)."""
    return least_slack_conditioned(A, b, lo, hi)[:2]


def least_slack_conditioned(A, b, lo, hi):
    """The least-squares slack s* = argmin_{lo <= x <= hi} |max(0, -(A x + b))|.

    For infeasible problems (s* != 0): the candidates that can only give
    s* = 0 are left out, so a feasible problem may come back uncertified.

    Args:
        A (k, m), b (k,): the rows in the units the least squares weighs them.
        lo, hi: (m,) bounds of unit scale.

    Returns:
        (s, residual, cond): s* >= 0 of the best candidate, its KKT residual
        (dimensionless; 0 at the exact answer, up to rounding) and the
        condition of its least squares, cond(A_SF) (1 at a vertex): s* is
        computed to about eps cond (|A x| + |b|).
    """
    k, m = A.shape
    dt = A.dtype
    tiny = jnp.finfo(dt).tiny
    F, H, S = _masks(k, m, True)
    a = [[A[j, i] for i in range(m)] for j in range(k)]
    norms = [jnp.sqrt(_dot(a[j], a[j])) for j in range(k)]
    fixed = [jnp.where(F[i], jnp.zeros((), dt), jnp.where(H[i], hi[i], lo[i])) for i in range(m)]
    c = [_dot(a[j], fixed) + b[j] for j in range(k)]
    # Gram-Schmidt of the free columns of A_S: A_SF = Q U, U = T^T upper
    # triangular; a column's floor is relative to its own norm.
    cols = [[jnp.where(S[j] & F[i], a[j][i], 0.0) for j in range(k)] for i in range(m)]
    col_norms = [jnp.maximum(jnp.sqrt(sum(jnp.where(S[j], a[j][i] ** 2, 0.0)
                                          for j in range(k))), tiny) for i in range(m)]
    floors = [1024 * jnp.finfo(dt).eps * n for n in col_norms]
    q, T, valid = _gram_schmidt(cols, F, floors)
    cs = [jnp.where(S[j], c[j], 0.0) for j in range(k)]
    z = [-_dot(q[i], cs) for i in range(m)]
    xf = [None] * m
    for i in reversed(range(m)):
        acc = z[i] - sum((T[t][i] * xf[t] for t in range(i + 1, m)), jnp.zeros((), dt))
        xf[i] = jnp.where(F[i], acc / T[i][i], 0.0)
    x = [jnp.where(F[i], xf[i], fixed[i]) for i in range(m)]
    r = [_dot(a[j], x) + b[j] for j in range(k)]
    mu = [jnp.where(S[j], jnp.maximum(-r[j], 0.0), 0.0) for j in range(k)]
    res = jnp.where(valid, jnp.zeros((), dt), jnp.inf)
    for j in range(k):
        dist = r[j] / jnp.maximum(norms[j], tiny)
        res = jnp.maximum(res, jnp.where(S[j], dist, -dist))
    for i in range(m):
        g = sum(a[j][i] * mu[j] for j in range(k))
        size = sum(jnp.abs(a[j][i]) * mu[j] for j in range(k)) + tiny
        res = jnp.maximum(res, jnp.where(F[i], jnp.maximum(lo[i] - x[i], x[i] - hi[i]),
                                         jnp.where(H[i], -g, g) / size))
    # The vertices: mu = the violations there; only the box signs to check.
    at_hi = np.array(list(itertools.product((False, True), repeat=m)), bool)
    # Written out over the <= 4 rows and coordinates, as the candidates are:
    # under vmap, small matrix products become batched dots, which cost more
    # here than the elementwise sums.
    V = [jnp.where(jnp.asarray(at_hi[:, i]), hi[i], lo[i]) for i in range(m)]
    mu_v = jnp.stack([jnp.maximum(-(_dot(a[j], V) + b[j]), 0.0) for j in range(k)], -1)
    g = jnp.stack([sum(mu_v[:, j] * a[j][i] for j in range(k)) for i in range(m)], -1)
    size = jnp.stack([sum(mu_v[:, j] * jnp.abs(a[j][i]) for j in range(k))
                      for i in range(m)], -1) + tiny
    res_v = jnp.max(jnp.where(jnp.asarray(at_hi), -g, g) / size, axis=1)
    mu = jnp.concatenate([mu_v, jnp.stack(mu, -1)])
    res = jnp.concatenate([jnp.maximum(res_v, 0.0), res])
    res = jnp.where(jnp.isnan(res), jnp.inf, res)
    best = jnp.argmin(res)
    # The condition of A_SF: its largest column norm over its smallest
    # Gram-Schmidt pivot (1 at a vertex, where no solve enters s*).
    big = functools.reduce(jnp.maximum, [jnp.where(F[i], col_norms[i], 0.0) for i in range(m)])
    small = functools.reduce(jnp.minimum, [jnp.where(F[i], T[i][i], jnp.inf) for i in range(m)])
    cond = big / jnp.maximum(small, tiny)
    cond = jnp.concatenate([jnp.ones(len(at_hi), dt), cond])
    return mu[best], res[best], jnp.maximum(cond[best], 1.0)
