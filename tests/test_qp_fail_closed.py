"""qp.solve fails closed: ill-posed data (a non-finite entry anywhere, an
empty box) is never reported feasible, rows of any finite scale are solved as
if well scaled, and the action that comes back is finite, inside the box and
differentiable. The fallback rule these tests pin down is stated in
docs/qp.md, "Failing closed"."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsrl_jax import qp

DTYPES = [np.float32, np.float64]
# Compiling a k >= 2 solve takes seconds, so every test here uses m = M and
# the one `solve` below: jit keeps one executable per (dtype, k), eight in
# all, and nothing is compiled per instance or per example.
M = 4
solve = jax.jit(qp.solve)


def x64(dt):
    return jax.enable_x64(dt == np.float64)


def run(dt, *args):
    """solve(*args) under the dtype's x64 setting, as numpy."""
    with x64(dt):
        u, info = solve(*args)
        return np.asarray(u), jax.tree.map(np.asarray, info)


def well_posed_problem(dt, k):
    """u_ref = (1, 1, 1/2, 1/4) in [-1, 1]^4 with rows u_0 <= 0, u_1 <= 1/2, u_2 <= 1/4.

    Every row is active: u = (0, 1/2, 1/4, 1/4) for k = 3, multipliers (1, 1/2, 1/4).
    """
    u_ref = np.array([1.0, 1.0, 0.5, 0.25], dt)
    A = -np.eye(M, dtype=dt)[:k]
    b = np.array([0.0, 0.5, 0.25], dt)[:k]
    return u_ref, A, b, -np.ones(M, dt), np.ones(M, dt)


def expected_u(k):
    return np.array([0.0, 0.5, 0.25][:k] + [1.0, 1.0, 0.5, 0.25][k:])


def random_problems(rng, n, k, m, dt):
    u = rng.normal(size=(n, m)) * 2.0
    A = rng.normal(size=(n, k, m))
    b = rng.normal(size=(n, k))
    width = rng.uniform(0.2, 2.0, size=(n, m))
    lo = rng.normal(size=(n, m)) * 0.3 - width
    return [x.astype(dt) for x in (u, A, b, lo, lo + 2 * width)]


@pytest.mark.parametrize("dt", DTYPES)
@pytest.mark.parametrize("k", [2, 3])
def test_nan_offset_is_infeasible_and_the_finite_rows_still_hold(dt, k):
    """Two or more rows, one offset NaN: the finite row u_0 <= 0 is violated by
    the clipped proposal (1, 1), so returning it must not count as feasible."""
    u_ref, A, b, lo, hi = well_posed_problem(dt, k)
    b[1] = np.nan
    u, info = run(dt, u_ref, A, b, lo, hi)
    # The fallback projects onto the box and the finite rows: row 1 is
    # dropped (a = 0, b = 0), rows 0 and 2 are enforced.
    b_drop, A_drop = b.copy(), A.copy()
    b_drop[1], A_drop[1] = 0.0, 0.0
    u_drop, info_drop = run(dt, u_ref, A_drop, b_drop, lo, hi)
    assert not info.feasible and info.violation == np.inf
    np.testing.assert_array_equal(u, u_drop)
    np.testing.assert_array_equal(info.multipliers, info_drop.multipliers)
    # 8 eps: the exact answer up to a few roundings.
    want = [0.0, 1.0, 0.25 if k == 3 else 0.5, 0.25]
    np.testing.assert_allclose(u, want, atol=8 * np.finfo(dt).eps)


def poisoned_and_fallback(args, which, idx, value):
    """(args with one entry set to `value`, the fallback data docs/qp.md states)."""
    bad = [a.copy() for a in args]
    bad[which][idx] = value
    ref = [a.copy() for a in args]
    u_ref, A, b, lo, hi = ref
    if which == 0:  # a non-finite u_ref_i is replaced by the middle of [lo_i, hi_i]
        u_ref[idx] = 0.5 * lo[idx] + 0.5 * hi[idx]
    elif which in (1, 2):  # a row with a non-finite entry is dropped (a = 0, b = 0)
        j = idx[0] if which == 1 else idx
        A[j], b[j] = 0.0, 0.0
    else:  # a non-finite bound fixes the coordinate at the other, finite bound
        point = hi[idx] if which == 3 else lo[idx]
        lo[idx] = hi[idx] = point
    return bad, ref


def fallback_action(dt, k, u_ref, A, b, lo, hi):
    """The documented action on (well-posed) fallback data, and its multipliers."""
    if k >= 2:
        u, info = run(dt, u_ref, A, b, lo, hi)
        return u, info.multipliers
    u = np.clip(u_ref, lo, hi)
    if k == 1:  # the box point maximising the row's margin a.u + b
        u = np.where(A[0] > 0, hi, np.where(A[0] < 0, lo, u))
    return u, np.zeros(k, dt)


@pytest.mark.parametrize("dt", DTYPES)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("k,which,idx", [
    (k, w, i) for k in range(4) for w, i in ((0, 0), (0, 2), (1, (0, 0)), (1, (1, 2)), (2, 0),
                                             (2, 1), (3, 1), (4, 0))
    if not (w in (1, 2) and (i[0] if w == 1 else i) >= k)])
def test_non_finite_input_gives_the_documented_fallback(dt, value, k, which, idx):
    args = list(well_posed_problem(dt, k))
    bad, ref = poisoned_and_fallback(args, which, idx, value)
    u, info = run(dt, *bad)
    u_want, lam_want = fallback_action(dt, k, *ref)
    assert not info.feasible and info.violation == np.inf
    # Bit for bit: k >= 2 runs the same executable on the fallback data, and
    # k <= 1 only selects among bounds and clip(u_ref).
    np.testing.assert_array_equal(u, u_want)
    np.testing.assert_array_equal(info.multipliers, lam_want)
    assert np.isfinite(u).all()
    lo, hi = bad[3], bad[4]
    inside = np.isfinite(lo) & np.isfinite(hi)
    assert np.all((u >= lo) & (u <= hi) | ~inside)


@pytest.mark.parametrize("dt", DTYPES)
@pytest.mark.parametrize("k", [0, 1, 2])
def test_empty_box_is_infeasible_and_fixes_its_coordinate_at_the_midpoint(dt, k):
    u_ref, A, b, lo, hi = well_posed_problem(dt, k)
    lo[1], hi[1] = 2.0, 1.0  # lo_1 > hi_1
    u, info = run(dt, u_ref, A, b, lo, hi)
    lo_f, hi_f = lo.copy(), hi.copy()
    lo_f[1] = hi_f[1] = 1.5
    u_f, _ = fallback_action(dt, k, u_ref, A, b, lo_f, hi_f)
    assert not info.feasible and info.violation == np.inf
    np.testing.assert_array_equal(u, u_f)
    rest = [0, 2, 3]
    assert u[1] == 1.5 and np.all(u[rest] >= -1) and np.all(u[rest] <= 1)


@pytest.mark.parametrize("scale", [1e19, 1e20, 1e30, 1e-19, 1e-20, 1e-30])
@pytest.mark.parametrize("rows", ["first", "all"])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_float32_rows_far_from_unit_scale_are_enforced(scale, rows, k):
    """Scaling a row leaves its halfspace alone; float32 squares overflow from
    ~1e19 and underflow below ~1e-19, which dropped such rows."""
    u_ref, A, b, lo, hi = well_posed_problem(np.float32, k)
    s = np.ones(k)
    s[: (1 if rows == "first" else k)] = scale
    A32, b32 = (A * s[:, None]).astype(np.float32), (b * s).astype(np.float32)
    u, info = run(np.float32, u_ref, A32, b32, lo, hi)
    assert info.feasible
    # float32(0.5 s) / float32(s) = 0.5 exactly (halving commutes with
    # rounding), so the rows are the unscaled halfspaces; 8 eps covers the
    # roundings of the closed form / polish.
    np.testing.assert_allclose(u, expected_u(k), atol=8 * 1.2e-7)
    # Multipliers belong to the rows as given: u = clip(u_ref + A^T lam).
    lam = np.asarray(info.multipliers, np.float64)
    np.testing.assert_allclose(lam * s, [1.0, 0.5, 0.25][:k], rtol=1e-5)
    np.testing.assert_allclose(np.clip(u_ref + A32.astype(np.float64).T @ lam, lo, hi), u,
                               atol=1e-6)


@pytest.mark.parametrize("dt", DTYPES)
@pytest.mark.parametrize("k", [1, 2, 3])
def test_power_of_two_row_scaling_is_bit_exact(dt, k):
    """A row times 2^p is the same halfspace, and the solver sees it as the
    same bits: u is bit-identical and each multiplier is exactly 2^-p times.
    k >= 2 infeasible instances are left out: the least-violation action
    weighs rows by their scale, so scaling them poses another problem."""
    n = 200
    rng = np.random.default_rng(20 + k)
    data = random_problems(rng, n, k, M, dt)
    p = rng.integers(-60, 61, size=(n, k))
    scaled = list(data)
    scaled[1] = (data[1] * np.ldexp(1.0, p)[:, :, None]).astype(dt)
    scaled[2] = (data[2] * np.ldexp(1.0, p)).astype(dt)
    checked = 0
    for i in range(n):
        u, info = run(dt, *(x[i] for x in data))
        u2, info2 = run(dt, *(x[i] for x in scaled))
        assert info.feasible == info2.feasible
        if k >= 2 and not info.feasible:
            continue
        checked += 1
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(info.multipliers,
                                      info2.multipliers * np.ldexp(1.0, p[i]).astype(dt))
    assert checked >= n // 3


@pytest.mark.parametrize("dt,dist", [(np.float32, 1e7), (np.float64, 1e16)])
def test_far_satisfied_row_does_not_hide_the_others(dt, dist):
    """A row at distance `dist` that holds on the whole box (and a zero row with
    b = dist) must not make the other rows' violations look like rounding:
    32 eps x dist exceeds the violation 1 of row 0 at the clipped proposal."""
    u_ref, lo, hi = np.ones(M, dt), -np.ones(M, dt), np.ones(M, dt)
    for a, b in (([1e-3, 0.0, 0.0, 0.0], 1e-3 * dist), ([0.0, 0.0, 0.0, 0.0], dist)):
        A = np.array([[-1.0, 0.0, 0.0, 0.0], a], dt)
        u, info = run(dt, u_ref, A, np.array([0.0, b], dt), lo, hi)
        assert info.feasible
        np.testing.assert_allclose(u, [0.0, 1.0, 1.0, 1.0], atol=4 * np.finfo(dt).eps)


def _retrace(monkeypatch):
    """A jit of a new function around the solver's core, so it traces the
    patched kernel: jit keeps traces per function object, and the module's
    own holds the one it made of the real kernel."""
    core = qp._solve.__wrapped__
    monkeypatch.setattr(qp, "_solve", jax.jit(lambda *a: core(*a)))


def test_a_wrong_feasibility_claim_is_refused(monkeypatch):
    """The row check at the returned u: a kernel that ignores its row and
    claims feasibility is not believed."""
    def ignores_the_row(u_ref, a, b, lo, hi, c):
        return jnp.clip(u_ref, lo, hi), jnp.zeros((), u_ref.dtype), jnp.ones((), bool)

    monkeypatch.setattr(qp._qp_one, "solve_one", ignores_the_row)
    _retrace(monkeypatch)
    u_ref, A, b, lo, hi = well_posed_problem(np.float32, 1)
    # A new function object, so jit traces the patched kernel.
    u, info = jax.jit(lambda *a: qp.solve(*a))(u_ref, A, b, lo, hi)
    assert not bool(info.feasible) and float(info.violation) == 1.0


def test_a_non_finite_kernel_result_falls_back_to_the_clip(monkeypatch):
    def nan_kernel(u_ref, a, b, lo, hi, c):
        nan = jnp.full_like(u_ref, jnp.nan)
        return nan, jnp.asarray(jnp.nan, u_ref.dtype), jnp.ones((), bool)

    monkeypatch.setattr(qp._qp_one, "solve_one", nan_kernel)
    _retrace(monkeypatch)
    u_ref, A, b, lo, hi = well_posed_problem(np.float32, 1)

    def loss(*a):
        u, info = qp.solve(*a)
        return jnp.sum(u ** 2), (u, info)

    g, (u, info) = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4), has_aux=True))(
        u_ref, A, b, lo, hi)
    assert not bool(info.feasible) and float(info.violation) == np.inf
    np.testing.assert_array_equal(u, np.clip(u_ref, lo, hi))
    np.testing.assert_array_equal(info.multipliers, [0.0])
    assert all(np.isfinite(np.asarray(x)).all() for x in g)


def _loss(w, *args):
    u, info = qp.solve(*args)
    return u @ w + jnp.sum(u ** 2)


_batched_grad = jax.jit(jax.vmap(jax.grad(_loss, argnums=(1, 2, 3, 4, 5))))


# float32, what ships. A k >= 2 gradient takes ~15 s to compile, which is
# what the `slow` mark on k = 2 is for (the rest of the file takes ~55 s).
@pytest.mark.parametrize("k", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_gradients_stay_finite_under_jit_and_vmap(k):
    """Every argument poisoned in turn (nan, +-inf), an empty box, and rows
    at 1e+-30: all derivatives are finite."""
    dt = np.float32
    rng = np.random.default_rng(k)
    cases = []
    for which, idx in ((0, (1,)), (1, (0, 2)), (2, (0,)), (3, (2,)), (4, (0,))):
        for value in (np.nan, np.inf, -np.inf):
            args = random_problems(rng, 1, k, M, dt)
            args[which][(0, *idx)] = value
            cases.append(args)
    args = random_problems(rng, 1, k, M, dt)
    args[3][0, 1], args[4][0, 1] = args[4][0, 1], args[3][0, 1]  # empty box
    cases.append(args)
    for s in (1e30, 1e-30):
        args = random_problems(rng, 1, k, M, dt)
        args[1], args[2] = (args[1] * s).astype(dt), (args[2] * s).astype(dt)
        cases.append(args)
    data = [np.concatenate([c[i] for c in cases]) for i in range(5)]
    w = rng.normal(size=(len(cases), M)).astype(dt)
    for g in _batched_grad(w, *data):
        assert np.isfinite(np.asarray(g)).all()


# The property test. Rows are drawn at scales 10^-30 .. 10^30, any argument
# may hold nan / +-inf, and a box coordinate may be empty; k = 0..3 and
# m = 1..4, the m < 4 problems embedded in M = 4 coordinates fixed at 0
# (lo = hi = u_ref = 0, zero columns of A), which changes neither the
# problem, its scale max|u_ref, lo, hi| nor any row, and keeps to the eight
# executables of `solve`. Whatever comes back, `feasible` is never True for
# an action that is non-finite, outside the box, or violates a row by more
# than
#
#   TOL_EPS * eps * (|a_j|_1 * sigma + |b_j|)
#
# in float64 arithmetic on the given data. |a_j|_1 sigma + |b_j| bounds the
# terms of a_j u + b_j (|u| <= S = max|u_ref, lo, hi| <= sigma), so relative
# to the row's own scale max|a_j, b_j| the tolerance is TOL_EPS eps kappa
# with kappa <= m sigma / S + 1 the condition of the data: sigma / S is the
# spread between the box scale S and the rows' distances from the origin
# (sigma = S for k = 1; for k >= 2 distances enter up to qp.FAR * S -- a
# farther row holds on the whole box or empties it, so it cannot excuse a
# violation of a feasible answer). The solver certifies qp.CERT_EPS = 2048
# eps of the same quantity in its working precision; its check's rounding
# and that of the float64 residual below are (m + 1) eps each, so
# TOL_EPS = 4096 leaves a factor ~2 and no dropped or unenforced row fits
# in it unless its violation is itself within rounding of zero.
TOL_EPS = 4096
VALUES = st.sampled_from([np.nan, np.inf, -np.inf])


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(dt=st.sampled_from(DTYPES), k=st.integers(0, 3), m=st.integers(1, M),
       seed=st.integers(0, 2**16), log_scales=st.lists(st.floats(-30, 30), min_size=3,
                                                       max_size=3),
       poison=st.lists(st.tuples(st.integers(0, 4), st.integers(0, 15), VALUES), max_size=2),
       empty=st.booleans())
def test_feasible_is_never_claimed_for_a_bad_action(dt, k, m, seed, log_scales, poison, empty):
    rng = np.random.default_rng(seed)
    u_ref, A, b, lo, hi = (x[0] for x in random_problems(rng, 1, k, m, np.float64))
    scales = 10.0 ** np.array(log_scales[:k])
    A, b = A * scales[:, None], b * scales
    if empty:
        i = rng.integers(m)
        lo[i], hi[i] = hi[i], lo[i]
    args = [np.array(x, dt) for x in (u_ref, A, b, lo, hi)]
    for which, pos, value in poison:
        if args[which].size:
            args[which].flat[pos % args[which].size] = value
    pad = M - m
    padded = [np.pad(args[0], (0, pad)), np.pad(args[1], ((0, 0), (0, pad))), args[2],
              np.pad(args[3], (0, pad)), np.pad(args[4], (0, pad))]
    u, info = run(dt, *padded)
    assert np.all(u[m:] == 0)
    u, feasible = u[:m].astype(np.float64), bool(info.feasible)
    u_ref, A, b, lo, hi = (x.astype(np.float64) for x in args)
    well_posed = all(np.isfinite(x).all() for x in args) and np.all(lo <= hi)
    box = np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)
    assert np.isfinite(u).all()
    assert np.all((u >= lo) & (u <= hi) | ~box)
    if not well_posed:
        assert not feasible and info.violation == np.inf
    if not feasible:
        return
    S = np.max(np.abs(np.concatenate([u_ref, lo, hi])))
    norms = np.linalg.norm(A, axis=1)
    dist = np.where(norms > 0, np.abs(b) / np.where(norms > 0, norms, 1.0), np.abs(b))
    sigma = S if k <= 1 else max(S, np.max(np.minimum(dist, qp.FAR * S), initial=0.0))
    tol = TOL_EPS * np.finfo(dt).eps * (np.abs(A).sum(axis=1) * sigma + np.abs(b))
    assert np.all(A @ u + b >= -tol), (A @ u + b, tol)
    assert info.violation == 0.0
