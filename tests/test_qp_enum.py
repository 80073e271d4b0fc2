"""Tests of the k >= 2 enumeration (`dsrl_jax._qp_enum`) and of `_when_any`,
the batching rule that runs the slower tiers only on the instances that need
them. `tests/test_qp.py` checks the public `qp.solve` built on them."""

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from dsrl_jax import _qp_dual, _qp_enum, _qp_kkt, _qp_one, _when_any, qp
from tests.test_qp import batched_solve, kkt_residuals, make_instances

# ---------------------------------------------------------------- _when_any

_seen = []


def _doubled(x):
    # Records how many instances each call of the costly branch received.
    jax.debug.callback(lambda v: _seen.append(v.shape[0] if v.ndim else 1), x[..., 0])
    return 2.0 * x, jnp.sum(x)


def _apply(flag, x):
    return _when_any.when_any(_doubled, flag, x)


@pytest.mark.parametrize("n,n_flagged", [(1, 1), (130, 0), (130, 70), (1000, 1000),
                                         (1000, 333)])
def test_when_any_runs_the_branch_on_the_flagged_instances_only(n, n_flagged):
    """fn's value where flagged and zeros elsewhere, and fn is handed at most
    n_flagged + CHUNK - 1 instances in all (chunks of n / BULK, then CHUNK):
    the work follows the flagged count, not the batch."""
    rng = np.random.default_rng(n + n_flagged)
    x = rng.normal(size=(n, 3)).astype(np.float32)
    flag = np.zeros(n, bool)
    flag[rng.choice(n, n_flagged, replace=False)] = True
    _seen.clear()
    y, s = jax.block_until_ready(jax.jit(jax.vmap(_apply))(flag, x))
    np.testing.assert_array_equal(np.asarray(y), np.where(flag[:, None], 2 * x, 0.0))
    np.testing.assert_allclose(np.asarray(s), np.where(flag, x.sum(1), 0.0), rtol=1e-6)
    assert n_flagged <= sum(_seen) <= n_flagged + _when_any.CHUNK - 1


def test_when_any_merges_nested_vmaps_into_one_batch():
    """vmap(vmap(.)) (seeds x batch) gives the per-instance semantics, and
    the branch still sees only the flagged instances of the merged batch."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 50, 3)).astype(np.float32)
    flag = rng.random((4, 50)) < 0.1
    _seen.clear()
    y, _ = jax.block_until_ready(jax.jit(jax.vmap(jax.vmap(_apply)))(flag, x))
    np.testing.assert_array_equal(np.asarray(y), np.where(flag[..., None], 2 * x, 0.0))
    assert flag.sum() <= sum(_seen) <= flag.sum() + _when_any.CHUNK - 1
    # Unbatched, with a batch of one, and with an unbatched argument.
    y1, _ = _apply(jnp.asarray(True), x[0, 0])
    np.testing.assert_array_equal(np.asarray(y1), 2 * x[0, 0])
    y2, _ = jax.vmap(_apply, in_axes=(0, None))(flag[0], x[0, 0])
    np.testing.assert_array_equal(np.asarray(y2), np.where(flag[0][:, None], 2 * x[0, 0], 0.0))


def test_when_any_inside_a_differentiated_function():
    """On stop_gradient-ed data (as the solver uses it) grad and jacfwd pass
    through, and the value it feeds forward is the one of the branch."""
    def f(x):
        y, _ = _when_any.when_any(_doubled, jnp.asarray(True), jax.lax.stop_gradient(x))
        return jnp.sum(y * x)

    x = jnp.arange(3.0)
    np.testing.assert_allclose(jax.grad(f)(x), 2 * x)
    np.testing.assert_allclose(jax.vmap(jax.grad(f))(jnp.stack([x, x + 1])),
                               2 * np.stack([x, x + 1]))
    np.testing.assert_allclose(jax.jacfwd(f)(x), 2 * x)


# ---------------------------------------------------------------- enumeration

def _clarabel(u, A, b, lo, hi):
    m, k = len(u), len(b)
    G = sp.csc_matrix(np.vstack([-A, np.eye(m), -np.eye(m)]))
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-13
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.eye(m)), -u, G,
                                 np.concatenate([b, hi, -lo]),
                                 [clarabel.NonnegativeConeT(k + 2 * m)], s).solve()
    return np.array(sol.x) if "Solved" in str(sol.status) else None


@pytest.mark.parametrize("k,m", [(2, 2), (2, 4), (3, 3), (4, 2), (4, 4)])
def test_enumeration_alone_finds_the_projection_float64(k, m):
    """`project` on its own (no fallback) against Clarabel, on unit rows of
    generic data: every feasible instance has an optimal candidate with
    independent active constraints, so the best candidate's residual is
    rounding (<= 64 eps, ENUM_EPS) and its point is the solution up to the
    oracle's 1e-13 tolerances times the rows' conditioning (<= 1e-8 here)."""
    rng = np.random.default_rng(10 * k + m)
    n = 300
    u, A, b, lo, hi = make_instances(rng, n, k, m, degenerate=False)
    A = A / np.linalg.norm(A, axis=2, keepdims=True)
    b = b + 1.0  # mostly feasible
    with jax.enable_x64(True):
        x, lam, res = (np.asarray(v) for v in jax.jit(jax.vmap(_qp_enum.project))(u, A, b, lo, hi))
    found = 0
    for i in range(n):
        ref = _clarabel(u[i], A[i], b[i], lo[i], hi[i])
        if ref is None:
            continue
        found += 1
        assert res[i] <= qp.ENUM_EPS * np.finfo(np.float64).eps, i
        assert np.abs(x[i] - ref).max() <= 1e-8, i
        # The multipliers are the KKT multipliers of that point.
        r = kkt_residuals(*(v[i:i + 1] for v in (u, A, b, lo, hi, x, lam)), np.zeros((1, k)))
        assert max(r.values()) <= 1e-12, (i, r)
    assert found >= n // 2


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_row_that_touches_the_box_at_a_vertex_is_answered_in_closed_form(dtype):
    """A row a.u + b >= 0 whose largest value over the box is 0 up to a few
    ulps (b = -a.v, v the box vertex that maximises a.u) is feasible only at v
    (up to rounding). The one-row closed form can then see g < 0 at every
    breakpoint although g(+inf) >= 0; with far_when_unreached it answers v
    with a finite multiplier, so `project_few` and `project_worst_row`
    certify the instance (a second row, satisfied everywhere on the box,
    makes it k = 2) instead of leaving it to the active-set method, and
    qp.solve returns v. "v" up to rounding: a box point where the row holds
    up to its evaluation's rounding plus the 3 ulps of b, below
    16 eps (|a|_1 + |b|), lies within that over |a_i| of v_i. The data are
    built so that the unreached case occurs (else the test would check
    nothing)."""
    rng = np.random.default_rng(3)
    n, m = 4000, 3
    with jax.enable_x64(dtype == np.float64):
        a = rng.normal(size=(n, m)).astype(dtype)
        lo, hi = -np.ones((n, m), dtype), np.ones((n, m), dtype)
        v = np.where(a > 0, hi, lo)
        b = (-(a.astype(np.float64) * v).sum(1)).astype(dtype)
        b = b + rng.integers(-3, 4, size=n).astype(dtype) * np.spacing(np.abs(b)).astype(dtype)
        u = (2 * rng.normal(size=(n, m))).astype(dtype)
        c = jax.vmap(lambda r: _qp_kkt.row_scale(r[None])[0])(a)
        _, lam_k1, feasible = jax.jit(jax.vmap(_qp_one.solve_one))(u, a, b, lo, hi, c)
        unreached = np.asarray(feasible) & (np.asarray(lam_k1) >= np.sqrt(np.finfo(dtype).max))
        assert unreached.sum() >= 10
        A = np.stack([a, a], 1)
        B = np.stack([b, np.full(n, 10.0, dtype)], 1)
        tol = qp.ENUM_EPS * np.finfo(dtype).eps
        eps = np.finfo(dtype).eps
        near = (16 * eps * (np.abs(a).sum(1) + np.abs(b)))[:, None] / np.abs(a)
        for project in (_qp_enum.project_few, _qp_enum.project_worst_row):
            x, lam, res = (np.asarray(t) for t in jax.jit(jax.vmap(project))(u, A, B, lo, hi))
            assert np.all(res[unreached] <= tol)
            assert np.all(np.isfinite(lam[unreached]))
            assert np.all(np.abs(x - v)[unreached] <= near[unreached])
        x, info = jax.jit(jax.vmap(qp.solve))(u, A, B, lo, hi)
        assert np.all(np.abs(np.asarray(x) - v)[unreached] <= near[unreached])
        assert np.all(np.asarray(info.feasible)[unreached])


@pytest.mark.parametrize("k,m", [(2, 2), (3, 3), (4, 2), (4, 4)])
def test_least_slack_matches_wolfe_float64(k, m):
    """The enumerated least-squares slack equals Wolfe's nearest point (an
    independent finite method) on infeasible instances: s* is unique, so the
    two agree to rounding (1e-10 relative to the data's unit scale)."""
    rng = np.random.default_rng(20 * k + m)
    n = 2000
    _, A, b, lo, hi = make_instances(rng, n, k, m, degenerate=False)
    b = b - 2.0  # mostly infeasible
    with jax.enable_x64(True):
        s, res = jax.jit(jax.vmap(_qp_enum.least_slack))(A, b, lo, hi)
        w = jax.jit(jax.vmap(lambda *a: _qp_dual.min_norm_slack(*a, jnp.asarray(True), 200)))(
            A, b, lo, hi)
        s, res, w = np.asarray(s), np.asarray(res), np.asarray(w)
    infeasible = w.max(axis=1) > 1e-6
    assert infeasible.sum() >= n // 4
    assert np.all(res[infeasible] <= qp.ENUM_EPS * np.finfo(np.float64).eps)
    np.testing.assert_allclose(s[infeasible], w[infeasible], atol=1e-10 * (1 + np.abs(b).max()))


@pytest.mark.parametrize("k,m", [(4, 4), (4, 2), (2, 4)])
def test_four_rows_exact_against_clarabel_float64(k, m):
    """qp.solve with k = 4 or m = 4, the enumeration's largest tables, on
    the mixed data of tests/test_qp.py (degenerate and infeasible included)."""
    rng = np.random.default_rng(30 * k + m)
    n = 400
    data = make_instances(rng, n, k, m)
    with jax.enable_x64(True):
        u, info = batched_solve(*data)
        u, feas = np.asarray(u), np.asarray(info.feasible)
    lam, slack = np.asarray(info.multipliers), np.asarray(info.slack)
    res = kkt_residuals(*(x[feas] for x in (*data, u, lam, slack)))
    assert max(res.values()) <= 1e-9, res
    errs = []
    for i in range(n):
        ref = _clarabel(*(x[i] for x in data))
        if ref is not None and feas[i]:
            errs.append(np.abs(ref - u[i]).max())
    assert len(errs) >= n // 3 and max(errs) <= 1e-7


def test_enumerated_shapes():
    """Up to 4 rows and 4 coordinates are enumerated; larger shapes and one
    row are not (one row has its own closed form)."""
    assert _qp_enum.supported(2, 2) and _qp_enum.supported(4, 4)
    assert not _qp_enum.supported(1, 3)
    assert not _qp_enum.supported(5, 2) and not _qp_enum.supported(2, 5)


def _scaled(u, A, b, lo, hi):
    """The batch's data as `qp._solve_rows` hands it to its tiers (`qp._Scaled`)."""
    e_row = jax.vmap(lambda A, b: _qp_kkt.binade(
        jnp.max(jnp.abs(jnp.concatenate([A, b[:, None]], 1)), 1)))(A, b)
    c = 2.0 ** (-e_row)
    return jax.vmap(qp._scale_rows)(u, A * c[..., None], b * c, lo, hi, e_row)


def _first_tiers(u, A, b, lo, hi):
    """Per instance, the first tier of `qp._solve_rows` that certifies it
    (0 the clip, t the t-th of `qp._TIERS`, -1 none: the active-set method)."""
    z = _scaled(u, A, b, lo, hi)
    eps = jnp.finfo(u.dtype).eps
    done = np.asarray(jax.vmap(lambda z: jnp.max(-(z.An @ jnp.clip(z.x0, z.lon, z.hin)
                                                  + z.bn)) <= qp.ENUM_EPS * eps)(z))
    first = np.where(done, 0, -1)
    for t, (tier, _) in enumerate(qp._TIERS, start=1):
        certified = np.asarray(jax.jit(jax.vmap(tier))(lo, hi, *z)[4])
        first = np.where((first < 0) & certified, t, first)
    return first


@pytest.mark.parametrize("k", [2, 3])
def test_infeasible_tier_accepts_near_opposite_rows_within_their_rounding_float32(k):
    """Two nearly opposite unit rows that both fail by g/2 at a point p of the
    box (a_2 = -a_1 + delta n, delta <= g / (9 |n|), so no point of the box
    meets both; for k = 3 a third random row), u_ref ~ N(0, 4): the
    slackened rows are tight at every least-violation point, so the
    tie-break projection is onto a face of zero width, reached at a small
    angle, with multipliers of 1e2 and more. The infeasible tier accepts a
    candidate within the rounding such a candidate has, ENUM_EPS eps (1 +
    cond(A_SF) + cond(A_RF) + |lam|_1) (`qp._infeasible_rows`), not within
    ENUM_EPS eps alone: it answers instances that the absolute tolerance
    sends on to the active-set method (at least half of them here), and
    every instance it answers has a least violation within what it accepted:
    float64's plus sqrt(k) times that rounding bound (each row's value is
    off by at most the accepted residual), plus 1e-6 (about 8 float32 eps of
    the data, as `test_float32_infeasible_matches_float64`). The tie-break
    (the distance to u_ref) is not checked here: offsets moved by the bound
    move it at first order by |lam|_1 bound / |u - u_ref| (its derivatives
    in the offsets are the multipliers), of order 1 on this data, which
    no answer of float32 would fail."""
    rng = np.random.default_rng(40 + k)
    n, m = 2000, 3
    a1 = rng.normal(size=(n, m))
    a1 /= np.linalg.norm(a1, axis=1, keepdims=True)
    direction = rng.normal(size=(n, m))
    g = rng.uniform(0.05, 0.3, size=n)
    delta = g / (9 * np.linalg.norm(direction, axis=1)) * rng.uniform(0.1, 1, size=n)
    a2 = -a1 + delta[:, None] * direction
    p = rng.uniform(-0.3, 0.3, size=(n, m))
    A = np.stack([a1, a2], 1)
    b = np.stack([-(a1 * p).sum(1) - g / 2, -(a2 * p).sum(1) - g / 2], 1)
    if k == 3:
        A = np.concatenate([A, rng.normal(size=(n, 1, m))], 1)
        b = np.concatenate([b, rng.normal(size=(n, 1))], 1)
    u, lo, hi = rng.normal(size=(n, m)) * 2, -np.ones((n, m)), np.ones((n, m))
    data = [x.astype(np.float32) for x in (u, A, b, lo, hi)]
    u32, info32 = batched_solve(*data)
    assert not np.asarray(info32.feasible).any()
    lam = np.abs(np.asarray(info32.multipliers)).sum(1)
    assert np.quantile(lam, 0.5) >= 100  # the data is ill conditioned, as meant
    z = _scaled(*data)
    tier = np.asarray(jax.jit(jax.vmap(qp._infeasible_rows))(lo, hi, *z)[4])
    eps = np.finfo(np.float32).eps

    def accepted(z):
        # The residual and the bound of the tier, in units of the data scale sigma.
        s_w, res_s, cond_s = _qp_enum.least_slack_conditioned(z.A_w, z.b_w / z.sigma, z.lon,
                                                              z.hin)
        _, lam_n, res, cond = _qp_enum.project_conditioned(
            z.x0, z.An, z.bn + s_w * z.inv_w * z.inv_n, z.lon, z.hin)
        bound = qp.ENUM_EPS * eps * (1 + cond_s + cond + jnp.sum(jnp.abs(lam_n)))
        return jnp.maximum(res_s, res) <= qp.ENUM_EPS * eps, bound * z.sigma

    absolute, bound = (np.asarray(x) for x in jax.jit(jax.vmap(accepted))(z))
    assert tier.sum() > absolute.sum()
    first = _first_tiers(*data)
    answered = first == 1 + [t for t, _ in qp._TIERS].index(qp._infeasible_rows)
    assert answered.sum() >= n // 2
    d64 = [x.astype(np.float64) for x in data]
    with jax.enable_x64(True):
        u64 = np.asarray(batched_solve(*d64)[0])
    u32 = np.asarray(u32).astype(np.float64)

    def violation(x):
        return np.linalg.norm(np.maximum(0, -(np.einsum("nkm,nm->nk", d64[1], x) + d64[2])),
                              axis=1)

    excess = violation(u32) - violation(u64)
    row_norm = np.linalg.norm(d64[1], axis=2).max(axis=1)  # bound is for unit rows
    assert np.all(excess[answered] <= np.sqrt(k) * (row_norm * bound)[answered] + 1e-6)


def test_each_tier_is_reached_and_answers_as_clarabel_does():
    """`qp._solve_rows` answers an instance by the first tier that certifies it:
    the clip, the most violated row alone, two rows or more (the table), the
    infeasible tier, or a row that is not the most violated alone. On generic
    data every tier is the first for some instances: (k, m) = (2, 2) reaches
    all but the last (there the infeasible tier, which projects on every
    candidate once its slack is 0, answers the instances with a feasible box
    vertex), (3, 3) the last too (about 0.1%); and on each tier's instances
    qp.solve is the projection (Clarabel; 1e-8 as above)."""
    rng = np.random.default_rng(7)
    reached = set()
    for n, k, m in ((20000, 2, 2), (20000, 3, 3)):
        u, A, b = rng.normal(size=(n, m)) * 2, rng.normal(size=(n, k, m)), rng.normal(size=(n, k))
        lo, hi = -np.ones((n, m)), np.ones((n, m))
        with jax.enable_x64(True):
            first = _first_tiers(u, A, b, lo, hi)
            x, info = batched_solve(u, A, b, lo, hi)
            x, feasible = np.asarray(x), np.asarray(info.feasible)
        for t in range(len(qp._TIERS) + 1):
            chosen = np.flatnonzero(first == t)
            reached |= {t} if chosen.size else set()
            for i in chosen[:10]:
                ref = _clarabel(u[i], A[i], b[i], lo[i], hi[i])
                assert (ref is None) == (not feasible[i]), (k, t, i)
                if ref is not None:
                    assert np.abs(x[i] - ref).max() <= 1e-8, (k, t, i)
    assert reached == set(range(len(qp._TIERS) + 1)), reached
