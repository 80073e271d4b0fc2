"""The derivative's Gram solve (`_qp_kkt.psd_solve`) against numpy's in float64.

For k <= SMALL_K rows it is an unrolled LDL^T with dropped pivots, for more an
eigendecomposition; both must return a solution of the consistent system, and
for dependent rows the same M^T x (all that the derivative uses) as the
pseudo-inverse.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import _qp_kkt

EPS = np.finfo(np.float64).eps


def _cases(k, m, dependent, n=200, seed=0):
    rng = np.random.default_rng(seed + 10 * k + m + (100 if dependent else 0))
    out = []
    while len(out) < n:
        M = rng.normal(size=(k, m)) * np.exp(rng.normal(size=(k, 1)))  # unequal row norms
        if dependent:
            M[-1] = M[0] * rng.normal()
        rows = rng.random(k) < 0.85
        independent = M[rows] if not dependent else M[rows][: max(1, rows[:-1].sum())]
        scaled = independent / np.linalg.norm(independent, axis=1, keepdims=True)
        cond = np.linalg.cond(scaled @ scaled.T) if len(scaled) else 1.0
        if rows.any() and cond < 1e3:
            out.append((M, rows, rng.normal(size=m), cond))
    return out


@pytest.mark.parametrize("k, m", [(2, 3), (3, 3), (4, 4), (4, 6), (6, 8)])
@pytest.mark.parametrize("dependent", [False, True])
def test_gram_solve_matches_the_projection_onto_the_active_rows(k, m, dependent):
    solve = jax.jit(_qp_kkt.psd_solve)
    for M, rows, v, cond in _cases(k, m, dependent):
        Mr = M * rows[:, None]
        with jax.enable_x64(True):
            x = np.asarray(solve(jnp.asarray(M @ M.T), jnp.asarray(M @ v), jnp.asarray(rows)))
        assert x.dtype == np.float64
        assert np.all(x[~rows] == 0.0)
        # M_R^T x is the projection of v on the active rows' span, whatever x
        # dependent rows get. Bound: a backward-stable solve of the Jacobi-scaled
        # system (condition number `cond`) in k steps, 64 k cond eps of |v|.
        projection = np.linalg.pinv(Mr) @ Mr @ v
        assert np.max(np.abs(Mr.T @ x - projection)) <= 64 * k * cond * EPS * (
            1 + np.max(np.abs(v)) * np.max(np.abs(M)))
        if not dependent:  # independent rows: x is unique
            exact = np.linalg.lstsq(Mr[rows] @ Mr[rows].T, Mr[rows] @ v, rcond=None)[0]
            scale = np.linalg.norm(Mr[rows], axis=1)
            assert np.max(np.abs((x[rows] - exact) * scale ** 2)) <= 64 * k * cond * EPS * (
                1 + np.max(np.abs(exact * scale ** 2)))


def test_small_gram_solve_is_the_unrolled_factorisation():
    """k <= SMALL_K must not call LAPACK (the reason it exists)."""
    k = _qp_kkt.SMALL_K
    text = jax.jit(_qp_kkt.psd_solve).lower(jnp.eye(k), jnp.ones(k), jnp.ones(k, bool)).as_text()
    assert "eigh" not in text.lower() and "syevd" not in text.lower()
    big = jax.jit(_qp_kkt.psd_solve).lower(jnp.eye(k + 1), jnp.ones(k + 1),
                                           jnp.ones(k + 1, bool)).as_text()
    assert "eig" in big.lower() or "syevd" in big.lower()
