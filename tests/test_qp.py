"""Tests of dsrl_jax.qp: exactness against Clarabel and KKT certificates,
implicit gradients against finite differences, compositions and properties."""

import functools

import chex
import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from dsrl_jax import qp

GROUPS = [(k, m) for k in (1, 2, 3) for m in (2, 3, 6)]
N_PER_GROUP = 1150  # 9 groups -> 10,350 instances
HYP = settings(max_examples=25, deadline=None, derandomize=True)


def make_instances(rng, n, k, m, degenerate=True):
    """Random problems mixing inactive, active, box+row, degenerate, infeasible."""
    u = rng.normal(size=(n, m)) * 2.0
    A = rng.normal(size=(n, k, m))
    b = rng.normal(size=(n, k))
    width = rng.uniform(0.2, 2.0, size=(n, m))
    lo = rng.normal(size=(n, m)) * 0.3 - width
    hi = lo + 2 * width
    kind = rng.integers(0, 8, size=n) if degenerate else np.zeros(n, int)
    if k >= 2:  # near-parallel and exactly duplicated rows
        A[kind == 1, 1] = A[kind == 1, 0] + 1e-7 * rng.normal(size=(np.sum(kind == 1), m))
        A[kind == 2, 1], b[kind == 2, 1] = A[kind == 2, 0], b[kind == 2, 0]
    A[kind == 3, 0] = 0.0  # zero row, b either sign
    hi[kind == 4, 0] = lo[kind == 4, 0]  # fixed coordinate
    c = 0.5 * (lo + hi)  # kind 5: u_ref feasible-ish centre; kind 6: tiny margins
    u[kind == 5] = c[kind == 5]
    b[kind == 6] = -np.einsum("nkm,nm->nk", A[kind == 6], c[kind == 6]) + 1e-9
    return u, A, b, lo, hi


def clarabel_projection(u, A, b, lo, hi):
    m, k = len(u), len(b)
    G = sp.csc_matrix(np.vstack([-A, np.eye(m), -np.eye(m)]))
    h = np.concatenate([b, hi, -lo])
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-13
    s.tol_ktratio = 1e-11
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.eye(m)), -u, G, h,
                                 [clarabel.NonnegativeConeT(k + 2 * m)], s).solve()
    status = str(sol.status)
    if "Infeasible" in status:
        return None, False
    return np.array(sol.x), "Solved" in status


def kkt_residuals(u_ref, A, b, lo, hi, u, lam, slack, comp_scale=1.0):
    """Max stationarity/primal/dual/complementarity residuals (batched numpy)."""
    rows = np.einsum("nkm,nm->nk", A, u) + b + slack
    q = u - u_ref - np.einsum("nkm,nk->nm", A, lam)  # = nu_lo - nu_hi
    nu_lo, nu_hi = np.maximum(q, 0), np.maximum(-q, 0)
    inside = (u > lo + 1e-12) & (u < hi - 1e-12)
    return dict(
        stationarity=np.abs(np.where(inside, q, 0.0)).max(),
        primal=max(np.maximum(-rows, 0).max(), np.maximum(lo - u, 0).max(),
                   np.maximum(u - hi, 0).max()),
        dual=np.maximum(-lam, 0).max(),
        complementarity=max(np.abs(lam * rows / comp_scale).max(), np.abs(nu_lo * (u - lo)).max(),
                            np.abs(nu_hi * (hi - u)).max()),
    )


# Instances per compiled batch: every batch size below runs in chunks of this
# size, so each (k, m, dtype) compiles one batched solve that all tests share.
CHUNK = 500


@functools.cache
def _chunk_solve():
    return jax.jit(jax.vmap(qp.solve))


def batched_solve(*data):
    """``vmap(qp.solve)`` over the leading axis, as numpy, in chunks of CHUNK
    (the last one filled with copies of the first instance, then dropped)."""
    data = [np.asarray(x) for x in data]
    n = len(data[0])
    pad = -n % CHUNK
    data = [np.concatenate([x, np.repeat(x[:1], pad, axis=0)]) for x in data]
    parts = [_chunk_solve()(*(x[i:i + CHUNK] for x in data)) for i in range(0, n + pad, CHUNK)]
    return jax.tree.map(lambda *p: np.concatenate(p)[:n], *parts)


@pytest.mark.parametrize("k,m", GROUPS)
def test_exact_against_clarabel_and_kkt_float64(k, m):
    rng = np.random.default_rng(100 * k + m)
    data = make_instances(rng, N_PER_GROUP, k, m)
    with jax.enable_x64(True):
        u, info = batched_solve(*data)
        u, lam, slack = np.asarray(u), np.asarray(info.multipliers), np.asarray(info.slack)
        feas = np.asarray(info.feasible)
    assert np.isfinite(u).all() and np.isfinite(lam).all()
    sel = [x[feas] for x in (*data, u, lam, slack)]
    res = kkt_residuals(*sel)
    assert max(res.values()) <= 1e-9, res
    # Infeasible: the second projection onto the relaxed rows. Nearly
    # opposite rows make that set a slab of width ~eps with multipliers
    # ~1e4, so residuals are measured per unit multiplier there.
    sel = [x[~feas] for x in (*data, u, lam, slack)]
    if len(sel[0]):
        res = kkt_residuals(*sel, comp_scale=1 + sel[6].max(axis=1, keepdims=True))
        assert max(res.values()) <= 1e-8, res
    errs = []
    for i in range(N_PER_GROUP):
        ref, ok = clarabel_projection(*(x[i] for x in data))
        if ref is None:
            assert not feas[i], i
        elif ok:
            assert feas[i], i
            errs.append(np.abs(ref - u[i]).max())
    assert len(errs) >= 0.5 * N_PER_GROUP and max(errs) <= 1e-7
    # Infeasible: u minimises the squared violation over the box. Its
    # gradient -A^T s must push every coordinate against a bound.
    A, b, lo, hi = data[1:]
    s = np.maximum(0.0, -(np.einsum("nkm,nm->nk", A, u) + b))
    g = np.einsum("nkm,nk->nm", A, s)
    stage1 = (np.maximum(g, 0) * (hi - u) + np.maximum(-g, 0) * (u - lo)) / (1 + np.abs(g))
    # 1e-9 except for nearly opposite rows, where g is a cancellation of O(1)
    # terms (worst seen: 2.2e-8).
    assert stage1[~feas].max(initial=0.0) <= 1e-7
    np.testing.assert_allclose(s[~feas], slack[~feas], atol=1e-9)


@pytest.mark.parametrize("k,m", [(1, 3), (2, 3), (3, 6)])
def test_float32_matches_float64(k, m):
    rng = np.random.default_rng(7 + k + m)
    # Compare on the float32-rounded data: near-parallel rows are ill-posed
    # below float32 resolution, so those are generated well conditioned.
    data = [x.astype(np.float32) for x in make_instances(rng, 2000, k, m, degenerate=False)]
    with jax.enable_x64(True):
        u64 = np.asarray(batched_solve(*(x.astype(np.float64) for x in data))[0])
    u32, info = batched_solve(*data)
    assert u32.dtype == jnp.float32
    err = np.abs(np.asarray(u32) - u64).max(axis=1)
    feas = np.asarray(info.feasible)
    # Float32 accuracy is limited by the conditioning of the active rows,
    # whatever the algorithm: cond(A_RF) * eps * scale. Well-conditioned
    # instances (cond(A_RF A_RF^T) <= 100) must meet 1e-5; every instance must
    # lie within the float32 perturbation bound below.
    with jax.enable_x64(True):
        _, info64 = batched_solve(*(x.astype(np.float64) for x in data))
    lam = np.asarray(info64.multipliers)
    conds = np.ones(len(err))
    for i in range(len(err)):
        u_ref, A, _, lo, hi = (x[i] for x in data)
        w = u_ref + A.T @ lam[i]
        rows, free = lam[i] > 0, (w > lo) & (w < hi)
        if rows.any() and free.any():
            conds[i] = np.linalg.cond(A[rows][:, free].astype(np.float64))
    well = feas & (conds**2 <= 100)
    assert well.sum() > 0.9 * feas.sum()
    assert err[well].max() <= 1e-5
    eps = np.finfo(np.float32).eps
    bound = 1e-5 + 10 * eps * conds * (1 + np.abs(lam).max(1)) * (1 + np.abs(u64).max(1))
    assert np.all(err[feas] <= bound[feas])


@pytest.mark.parametrize("k,m,seed,degenerate,n", [
    (2, 3, 12, False, 3000), (3, 2, 13, False, 3000), (3, 6, 14, False, 3000),
    # Degenerate data (the accuracy benchmark's k = 2, m = 3 group) is where the
    # polish's fallback to the active-set iterate matters: without it the worst
    # error here was 9.2e-4.
    (2, 3, 203, True, 4000)])
def test_float32_infeasible_matches_float64(k, m, seed, degenerate, n):
    """The float32 least-violation action: its violation is minimal to float32
    accuracy on every instance, and it answers the tie-break (the nearest
    point to u_ref among those) as the float64 one does. The tie-break set is
    a thin face whose position can hinge on a near-zero coefficient
    (du/ds* ~ 1/a_ij), so the point itself is ill-conditioned and some
    instances move by more than 1e-4 along the face while their violation
    stays minimal (how many follows the vector extension and XLA's flags);
    its distance to u_ref is not: the float32 answer is no farther from
    u_ref than the float64 tie-break point beyond the certificate's
    tolerance, CERT_EPS eps of the data scale."""
    rng = np.random.default_rng(seed)
    data = [x.astype(np.float32) for x in make_instances(rng, n, k, m, degenerate=degenerate)]
    d64 = [x.astype(np.float64) for x in data]
    with jax.enable_x64(True):
        u64, info64 = batched_solve(*d64)
        u64, infeas = np.asarray(u64), ~np.asarray(info64.feasible)
        s64 = np.asarray(info64.slack)
    u32, info32 = batched_solve(*data)
    u32 = np.asarray(u32).astype(np.float64)
    assert infeas.sum() >= 100 and np.isfinite(u32).all()
    assert np.array_equal(~np.asarray(info32.feasible), infeas)
    A, b = d64[1], d64[2]

    def violation(u):  # norm of the row violations
        return np.linalg.norm(np.maximum(0, -(np.einsum("nkm,nm->nk", A, u) + b)), axis=1)

    # Relative to the float64 violation, floored at about 8 float32 eps of the
    # data's scale (below that float32 cannot resolve a violation).
    excess = (violation(u32) - violation(u64))[infeas] / (violation(u64)[infeas] + 1e-6)
    assert excess.max() <= 1e-2 and np.quantile(excess, 0.99) <= 1e-4
    slack_err = np.abs(np.asarray(info32.slack) - s64).max(axis=1)[infeas]
    # 99th percentile of the relative slack error: below 1e-5 on the host that
    # tuned this test, 2.0e-5 for (k, m) = (3, 6) on an AVX2 host (float32
    # rounding follows the vector extension); 5e-5 is about 400 float32 eps.
    assert np.quantile(slack_err / (1 + s64[infeas].max(axis=1)), 0.99) <= 5e-5
    u_ref = d64[0]
    farther = (np.linalg.norm(u32 - u_ref, axis=1) - np.linalg.norm(u64 - u_ref, axis=1))[infeas]
    scale = np.max(np.abs(np.concatenate([u_ref, d64[3], d64[4]], axis=1)), axis=1)[infeas]
    assert np.all(farther <= qp.CERT_EPS * np.finfo(np.float32).eps * scale)
    if degenerate:
        assert np.abs(u32 - u64).max(axis=1)[infeas].max() <= 5e-4


def test_zero_box_with_large_offsets_float32():
    """u_ref = lo = hi = 0: the data scale must come from b (a scale of `tiny`
    would overflow b / sigma: NaN slacks, infeasible reported feasible)."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(400, 3, 2)).astype(np.float32)
    z = np.zeros((400, 2), np.float32)
    for scale in (10.0, 1e3):
        b = (rng.normal(size=(400, 3)) * scale).astype(np.float32)
        u, info = batched_solve(z, A, b, z, z)
        assert np.isfinite(np.asarray(info.slack)).all() and np.all(np.asarray(u) == 0)
        np.testing.assert_array_equal(np.asarray(info.feasible), ~(b < 0).any(axis=1))
        np.testing.assert_allclose(info.slack, np.maximum(0, -b), rtol=1e-5, atol=1e-5 * scale)


@jax.jit
def _linear_functional(w_u, w_l, *a):
    u, info = qp.solve(*a)
    return u @ w_u + info.multipliers @ w_l


_functional_grad = jax.jit(jax.grad(_linear_functional, argnums=(2, 3, 4, 5, 6)))


@jax.jit
def _scaled_grad(scale, *a):
    return jax.grad(lambda *x: jnp.sum(qp.solve(*x)[0] ** 2) / scale**2,
                    argnums=(0, 1, 2, 3, 4))(*a)


@HYP
@given(seed=st.integers(0, 10_000), k=st.sampled_from([1, 2, 3]))
def test_gradients_match_finite_differences(seed, k):
    rng = np.random.default_rng(seed)
    args = [x[0] for x in make_instances(rng, 1, k, 3)]
    args[3], args[4] = -np.ones(3), np.ones(3)
    w_u, w_l = rng.normal(size=3), rng.normal(size=k)
    h = 1e-6
    # One batch: the base point, then each entry of each argument moved by +h, -h.
    entries = [(i, idx) for i in range(5) for idx in np.ndindex(args[i].shape)]
    batch = [np.repeat(a[None], 1 + 2 * len(entries), axis=0) for a in args]
    for j, (i, idx) in enumerate(entries):
        batch[i][1 + 2 * j][idx] += h
        batch[i][2 + 2 * j][idx] -= h
    with jax.enable_x64(True):
        u, info = batched_solve(*batch)
        if not info.feasible[0]:
            return
        grads = [np.asarray(g) for g in _functional_grad(w_u, w_l, *args)]
    lam = info.multipliers
    f = u @ w_u + lam @ w_l
    w = batch[0] + np.einsum("nkm,nk->nm", batch[1], lam)
    pattern = np.concatenate([lam > 0, w <= batch[3], w >= batch[4]], axis=1)
    for j, (i, idx) in enumerate(entries):
        plus, minus = 1 + 2 * j, 2 + 2 * j
        if not (np.array_equal(pattern[plus], pattern[0])
                and np.array_equal(pattern[minus], pattern[0])):
            continue  # the active set changes inside the FD step
        fd = (f[plus] - f[minus]) / (2 * h)
        assert abs(fd - grads[i][idx]) <= 1e-5 * (1 + abs(fd)), (i, idx)


def _composition_data(k):
    rng = np.random.default_rng(k)
    data = [x.astype(np.float32) for x in make_instances(rng, 8, max(k, 1), 3, False)]
    data[1], data[2] = data[1][:, :k], data[2][:, :k]
    return data


def _composition_loss(*a):
    return jnp.sum(qp.solve(*a)[0] ** 2)


@functools.cache
def _unbatched_grad(k):
    """The plain (un-transformed) gradient at instance 0: every transform's reference."""
    data = _composition_data(k)
    return jax.grad(_composition_loss, argnums=(0, 1, 2, 3, 4))(*(x[0] for x in data))


@pytest.mark.parametrize("transform", [jax.jit, lambda f: f], ids=["jit", "plain"])
@pytest.mark.parametrize("k", [0, 1, 3])
def test_jit_vmap_grad_compositions(transform, k):
    data = _composition_data(k)
    single = transform(qp.solve)
    u_loop = np.stack([np.asarray(single(*(x[i] for x in data))[0]) for i in range(8)])
    u_vmap = transform(jax.vmap(qp.solve))(*data)[0]
    np.testing.assert_allclose(u_vmap, u_loop, atol=1e-5)
    g = transform(jax.vmap(jax.grad(_composition_loss, argnums=(0, 1, 2, 3, 4))))(*data)
    for a, c in zip(g, _unbatched_grad(k), strict=True):
        np.testing.assert_allclose(a[0], c, rtol=1e-3, atol=1e-4)  # float32
        assert np.isfinite(a).all()


@pytest.mark.parametrize("k", [0, 1, 3])
def test_forward_and_reverse_mode_agree(k):
    """The JVP rule is transposed for VJP: jacfwd and jacrev give one Jacobian."""
    one = [x[0] for x in _composition_data(k)]
    jf = jax.jacfwd(lambda u: qp.solve(u, *one[1:])[0])(one[0])
    jr = jax.jacrev(lambda u: qp.solve(u, *one[1:])[0])(one[0])
    np.testing.assert_allclose(jf, jr, rtol=1e-4, atol=1e-5)


def test_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(*a):
        return jax.vmap(qp.solve)(*a)[0]

    rng = np.random.default_rng(0)
    for _ in range(3):
        f(*(x.astype(np.float32) for x in make_instances(rng, 8, 2, 3)))


finite = st.floats(-3, 3, allow_nan=False, width=64)


@HYP
@given(seed=st.integers(0, 10_000), k=st.sampled_from([1, 2, 3]),
       scale=st.sampled_from([1e-8, 1e-3, 1.0, 1e3, 1e8]))
def test_properties(seed, k, scale):
    rng = np.random.default_rng(seed)
    u_ref, A, b, lo, hi = (x[0] for x in make_instances(rng, 1, k, 3))
    u_ref, b, lo, hi = u_ref * scale, b * scale, lo * scale, hi * scale
    solve = jax.jit(qp.solve)
    with jax.enable_x64(True):
        u, info = solve(u_ref, A, b, lo, hi)
        u = np.asarray(u)
        assert np.isfinite(u).all() and np.isfinite(info.multipliers).all()
        assert np.all(u >= lo) and np.all(u <= hi)
        tol = 1e-9 * scale
        if info.feasible:
            assert np.all(A @ u + b >= -tol * (1 + np.abs(A).sum()))
            assert float(info.violation) == 0.0
        u2, _ = solve(u, A, b, lo, hi)  # idempotent
        np.testing.assert_allclose(u2, u, atol=1e-8 * scale)
        if info.feasible:  # a feasible reference is returned unchanged
            np.testing.assert_allclose(u2, u, atol=1e-9 * scale)
        else:
            assert float(info.violation) > 0
        g = _scaled_grad(scale, u_ref, A, b, lo, hi)
        assert all(np.isfinite(x).all() for x in g)


def test_special_rows():
    lo, hi = -np.ones(3, np.float32), np.ones(3, np.float32)
    u_ref = np.array([2.0, 0.0, -0.5], np.float32)
    zero_ok = qp.solve(u_ref, np.zeros((1, 3), np.float32), np.ones(1, np.float32), lo, hi)
    assert bool(zero_ok[1].feasible) and np.allclose(zero_ok[0], [1, 0, -0.5])
    zero_bad = qp.solve(u_ref, np.zeros((2, 3), np.float32), -np.ones(2, np.float32), lo, hi)
    assert not bool(zero_bad[1].feasible) and np.allclose(zero_bad[0], [1, 0, -0.5])
    a = np.array([[1.0, 1.0, 0.0]], np.float32)
    dup = qp.solve(u_ref, np.concatenate([a, a]), np.array([-1.5, -1.5], np.float32), lo, hi)
    one = qp.solve(u_ref, a, np.array([-1.5], np.float32), lo, hi)
    np.testing.assert_allclose(dup[0], one[0], atol=1e-6)
    fixed = qp.solve(u_ref, a, np.array([-1.5], np.float32), lo, lo)
    assert not bool(fixed[1].feasible) and np.allclose(fixed[0], lo)
    grads = jax.grad(lambda b: jnp.sum(qp.solve(u_ref, np.concatenate([a, a]), b, lo, hi)[0]))(
        np.array([-1.5, -1.5], np.float32))
    assert np.isfinite(grads).all()


@pytest.mark.parametrize("args,msg", [
    (((3,), (1, 2), (1,), (3,), (3,)), "A must have shape"),
    (((3,), (1, 3), (2,), (3,), (3,)), "b must have shape"),
    (((3,), (1, 3), (1,), (2,), (3,)), "lo must have shape"),
    (((2, 3), (1, 3), (1,), (3,), (3,)), "u_ref must have shape"),
    (((3,), (9, 3), (9,), (3,), (3,)), "at most 8 rows"),
])
def test_bad_shapes_raise_at_trace_time(args, msg):
    with pytest.raises(ValueError, match=msg):
        jax.jit(qp.solve)(*(jnp.zeros(s) for s in args))
