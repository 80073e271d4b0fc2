"""Reduced KKT systems of a fixed active pattern (private helpers of `dsrl_jax.qp`).

Once the active pattern of the projection is known -- the rows R with a
positive multiplier and the coordinates clamped to a bound -- the solution is
the solution of a small linear system. The same system gives the exact
multipliers (forward "polish") and, differentiated, the tangents (backward).
Inactive rows and clamped coordinates never enter the system.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def binade(x: jax.Array) -> jax.Array:
    """Integer e with x * 2^-e in [1/2, 1) for normal x >= 0.

    Read off the exponent bits, so no rounding is involved. Zero and subnormal
    x give the smallest e (x * 2^-e is then a normal number or 0), infinite
    and NaN x the largest; e is clamped so that 2^e and 2^-e are both normal.
    """
    fi = jnp.finfo(x.dtype)
    bias = fi.maxexp - 1
    bits = jax.lax.bitcast_convert_type(x, jnp.dtype(f"int{fi.bits}"))
    field = jax.lax.shift_right_logical(bits, jnp.asarray(fi.nmant, bits.dtype)) & (2 * bias + 1)
    return jnp.clip(field - (bias - 1), 1 - bias, bias - 1)


def pow2(e: jax.Array, dt) -> jax.Array:
    """2^e exactly, for integers e with 2^e normal (as `binade` returns)."""
    fi = jnp.finfo(dt)
    ity = jnp.dtype(f"int{fi.bits}")
    field = (e + (fi.maxexp - 1)).astype(ity)
    return jax.lax.bitcast_convert_type(field << jnp.asarray(fi.nmant, ity), dt)


def fold(op, x: jax.Array, init) -> jax.Array:
    """op-reduction of x's last (static, <= 8) axis, unrolled from `init`.

    Elementwise ops fuse into the kernel that consumes them, where a reduce
    is a kernel of its own: on the k = 1 hot path (a couple of dozen tiny
    kernels per call) each one costs several percent.
    """
    out = jnp.full(x.shape[:-1], init, x.dtype)
    for i in range(x.shape[-1]):
        out = op(out, x[..., i])
    return out


def row_scale(A: jax.Array) -> jax.Array:
    """2^-e_j per row of A (k, m), e_j the binade of max_i |A_ji|.

    Multiplying a row by it is exact and brings its largest entry to
    [1/2, 1), so the row's squares neither overflow nor underflow. The max
    is a `fold`, not a reduce, for the same fusion.
    """
    return pow2(-binade(fold(jnp.maximum, jnp.abs(A), 0.0)), A.dtype)


def box_pattern(w: jax.Array, lo: jax.Array, hi: jax.Array) -> tuple[jax.Array, ...]:
    """Classifies coordinates of w = u_ref + A^T lam against the box.

    A coordinate is free only when strictly inside (lo, hi); ties go to the
    bound (and to `lo` when lo == hi), i.e. weakly active bounds are kept.

    Returns:
        (free, clamped_lo, clamped_hi) boolean masks of shape (m,).
    """
    clo = w <= lo
    chi = (w >= hi) & ~clo
    return ~(clo | chi), clo, chi


def psd_solve(G: jax.Array, y: jax.Array, rows: jax.Array) -> jax.Array:
    """Minimum-norm solution of G x = y restricted to the `rows` mask.

    G is symmetric PSD (a Gram matrix of active rows). Linearly dependent
    active rows make G singular, so a Jacobi-scaled pseudo-inverse is used:
    it returns the minimum-norm multiplier change (a generalised Jacobian).
    """
    k = G.shape[0]
    if k == 0:
        return jnp.zeros((0,), G.dtype)
    both = rows[:, None] & rows[None, :]
    G = jnp.where(both, G, 0.0)
    diag = jnp.diagonal(G)
    scale = jnp.where(rows & (diag > 0), jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0)), 0.0)
    Gs = scale[:, None] * G * scale[None, :]
    if k == 1:
        g = Gs[0, 0]
        x = jnp.where(g > 0.5, (scale * y) / jnp.where(g > 0.5, g, 1.0), 0.0)
        return x * scale
    ys = jnp.where(rows, scale * y, 0.0)
    if k <= SMALL_K:
        solve = _ldl_solver(Gs, rows, k * 64 * jnp.finfo(G.dtype).eps)
    else:
        evals, vecs = jnp.linalg.eigh(Gs)
        cutoff = k * 64 * jnp.finfo(G.dtype).eps * jnp.maximum(jnp.max(evals), 1.0)
        inv = jnp.where(evals > cutoff, 1.0 / jnp.where(evals > cutoff, evals, 1.0), 0.0)
        solve = lambda r: vecs @ (inv * (vecs.T @ r))  # noqa: E731
    x = solve(ys)
    # One step of iterative refinement recovers the accuracy the factorisation loses.
    x = x + solve(ys - Gs @ x)
    return jnp.where(rows, x * scale, 0.0)


# Up to this many rows the Gram system is factorised by the unrolled LDL^T below
# (a few dozen scalar operations) instead of a LAPACK eigendecomposition, which
# costs about a microsecond per instance on a CPU whatever its size.
SMALL_K = 4


def _ldl_solver(Gs: jax.Array, rows: jax.Array, cutoff):
    """A solver of ``Gs x = r`` on the ``rows`` mask by LDL^T with dropped pivots.

    ``Gs`` is a Jacobi-scaled Gram matrix (unit diagonal on ``rows``). Pivot j is
    the squared distance of scaled row j from the span of the rows before it, so
    a pivot at or below ``cutoff`` marks a row dependent on earlier ones: its
    unknown is set to 0. For a consistent right-hand side (the derivative's, which
    lies in the rows' span) the result solves the system exactly, and ``M^T x``,
    all that the solution's tangent uses, is the same as the pseudo-inverse's.
    """
    k = Gs.shape[0]
    L = [[None] * k for _ in range(k)]
    d, inv_d = [], []  # the kept pivots and their inverses (0 for a dropped pivot)
    for j in range(k):
        dj = Gs[j, j] - sum(L[j][p] * L[j][p] * d[p] for p in range(j))
        okj = rows[j] & (dj > cutoff)
        inv = jnp.where(okj, 1.0 / jnp.where(okj, dj, 1.0), 0.0)
        d.append(jnp.where(okj, dj, 0.0))
        inv_d.append(inv)
        for i in range(j + 1, k):
            L[i][j] = (Gs[i, j] - sum(L[i][p] * L[j][p] * d[p] for p in range(j))) * inv

    def solve(r):
        z = []
        for j in range(k):
            z.append(r[j] - sum(L[j][p] * z[p] for p in range(j)))
        w = [z[j] * inv_d[j] for j in range(k)]
        x = [None] * k
        for j in reversed(range(k)):
            x[j] = w[j] - sum(L[i][j] * x[i] for i in range(j + 1, k))
        return jnp.stack(x)

    return solve


def polish(u_ref, A, b, lo, hi, rows, free, clo):
    """Exact multipliers and solution for a given active pattern.

    Solves A_RF (u_ref_F + A_RF^T lam_R) + A_RC u_C + b_R = 0 for lam_R by
    an SVD of the row-scaled A_RF rather than its Gram matrix: the Gram
    squares the condition number, and in float32 its smallest eigenvalue
    drowns in rounding (an infeasible pair of near-opposite rows with
    cond(A_RF) ~ 300 lost its second multiplier that way). Singular values
    below 64 eps of the largest are dropped (exactly dependent rows), which
    keeps every row pattern the active-set method accepts as independent.

    Args:
        u_ref, A, b, lo, hi: problem data (b may include a fixed slack).
        rows: (k,) mask of active rows.
        free: (m,) mask of free coordinates; clamped ones sit at `lo` where
            `clo`, else at `hi`.

    Returns:
        (u, lam) with lam >= 0 and zero off `rows`.
    """
    bound = jnp.where(clo, lo, hi)
    M = jnp.where(rows[:, None] & free[None, :], A, 0.0)
    Ac = jnp.where(rows[:, None] & ~free[None, :], A, 0.0)
    rhs = jnp.where(rows, -(M @ u_ref + Ac @ bound + b), 0.0)
    norms = jnp.linalg.norm(M, axis=1)
    scale = jnp.where(rows & (norms > 0), 1.0 / jnp.where(norms > 0, norms, 1.0), 0.0)
    U, sv, _ = jnp.linalg.svd(scale[:, None] * M, full_matrices=False)
    cutoff = 64 * jnp.finfo(A.dtype).eps * jnp.maximum(jnp.max(sv), 1.0)
    inv2 = jnp.where(sv > cutoff, 1.0 / jnp.where(sv > cutoff, sv, 1.0) ** 2, 0.0)
    lam = scale * (U @ (inv2 * (U.T @ (scale * rhs))))
    lam = jnp.where(rows, jnp.maximum(lam, 0.0), 0.0)
    u = jnp.where(free, u_ref + A.T @ lam, bound)
    return jnp.clip(u, lo, hi), lam


def pattern_jvp(primals, tangents):
    """Tangents (du, dlam) of the projection on its active pattern.

    primals = (u_ref, A, b, lo, hi, u, lam, c), c (k,) the rows' powers of
    two (`row_scale`); tangents = (du_ref, dA, db, dlo, dhi).

    Differentiates u_F = u_ref_F + A_RF^T lam_R, u_C = bound_C and
    A_R u + b_R = 0 (rows R: lam > 0; box pattern from u_ref + A^T lam).
    Linear in the tangents, so reverse mode follows by transposition.
    """
    u_ref, A, b, lo, hi, u, lam, c = primals
    du_ref, dA, db, dlo, dhi = tangents
    rows = lam > 0
    free, clo, _ = box_pattern(u_ref + A.T @ lam, lo, hi)
    dbound = jnp.where(clo, dlo, dhi)
    v = du_ref + dA.T @ lam
    # The system is solved for the rows times c, powers of two (exact), so
    # that M M^T does not overflow or underflow for rows far from unit scale;
    # the multiplier tangent of a row scaled by c is dlam / c. Non-finite
    # entries of A (ill-posed data, whose derivative need only be finite)
    # enter as 0; u_ref, lo and hi only choose the pattern, and u and lam
    # are finite, so no tangent meets a non-finite number.
    A = jnp.where(jnp.isfinite(A), A, 0.0)
    M = jnp.where(rows[:, None] & free[None, :], A, 0.0) * c[:, None]
    Ac = jnp.where(rows[:, None] & ~free[None, :], A, 0.0) * c[:, None]
    rhs = (dA @ u) * c + Ac @ dbound + db * c
    dlam_c = -psd_solve(M @ M.T, M @ jnp.where(free, v, 0.0) + rhs, rows)
    # M^T (not A^T): the same sum on the free coordinates (dlam is 0 off the
    # active rows), and rows with non-finite entries never enter it.
    du = jnp.where(free, v + M.T @ dlam_c, dbound)
    return du, dlam_c * c
