"""Finite exact active-set kernels for k >= 2 rows (private helpers of `dsrl_jax.qp`).

`goldfarb_idnani` is the dual active-set method of Goldfarb & Idnani (1983)
specialised to the identity Hessian (a Euclidean projection) on the stacked
constraints C x + d >= 0 (rows, then lower bounds, then upper bounds). It
starts at the unconstrained minimiser and repeatedly adds a violated
constraint, dropping active ones whose multiplier would turn negative. Every
full step strictly increases the dual objective, so no active set recurs and
the method stops after finitely many steps with the exact optimum (or a
Farkas certificate of infeasibility: a violated constraint whose normal lies
in the span of the active normals with no multiplier to drop).

`min_norm_slack` is Wolfe's (1976) nearest-point algorithm, finite by the
same kind of argument (the norm strictly decreases between corrals), applied
to the polytope Q = {-(A u + b) + p : u in box, 0 <= p <= R}; its minimum-norm
point is the unique least-squares row slack s* of an infeasible problem.

Both run in one `lax.while_loop` on fixed-size masked arrays; a cap on the
step count only guards against floating-point stalls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _project_out(N: jax.Array, mask: jax.Array, y: jax.Array):
    """Splits y = N_W^T r + z with z orthogonal to the active normals N_W.

    The active normals are kept linearly independent, so the masked Gram
    matrix (identity off the mask) is SPD. One step of iterative refinement
    brings the residual z to O(eps * cond) instead of O(eps * cond^2).
    """
    Nm = jnp.where(mask[:, None], N, 0.0)
    G = Nm @ Nm.T + jnp.diag(jnp.where(mask, 0.0, 1.0))
    fac = jax.scipy.linalg.cho_factor(G)
    r = jax.scipy.linalg.cho_solve(fac, Nm @ y)
    z = y - Nm.T @ r
    r = r + jax.scipy.linalg.cho_solve(fac, Nm @ z)
    return r, y - Nm.T @ r


def goldfarb_idnani(x0: jax.Array, C: jax.Array, d: jax.Array, run: jax.Array, max_steps: int):
    """Projects x0 onto {x : C x + d >= 0} (rows of C unit or zero).

    Args:
        x0: (n,) point to project.
        C, d: (nc, n) and (nc,) constraints, well scaled (|x0|, |d| ~ 1).
        run: () bool; False returns immediately (so a vmapped call can skip the work).
        max_steps: static cap on add/drop steps.

    Returns:
        (x, active (nc,), multipliers (nc,), infeasible ()).
    """
    nc, n = C.shape
    dt = x0.dtype
    eps = jnp.finfo(dt).eps
    tol = 32 * eps
    inf = jnp.asarray(jnp.inf, dt)

    def body(st):
        x, W, lam, p, lp, done, infeas, it = st
        s = C @ x + d
        cand = jnp.where(~W & (s < -tol), s, inf)
        p_new = jnp.argmin(cand)
        choose = p < 0
        optimal = choose & ~jnp.isfinite(cand[p_new])
        p_eff = jnp.where(choose, p_new, p)
        lp_eff = jnp.where(choose, 0.0, lp)
        n_p = C[p_eff]
        r, z = _project_out(C, W, n_p)
        zz = z @ z
        # With n independent active normals every normal is in their span.
        dep = (jnp.sum(W) >= n) | (zz <= (1024 * eps) ** 2)
        t2 = jnp.where(dep, inf, -s[p_eff] / jnp.where(dep, 1.0, zz))
        ratio = jnp.where(W & (r > tol), lam / jnp.where(r > tol, r, 1.0), inf)
        j = jnp.argmin(ratio)
        t1 = ratio[j]
        t = jnp.minimum(t1, t2)
        stuck = ~jnp.isfinite(t)
        stop = optimal | stuck
        full = t2 <= t1
        t = jnp.where(stop, 0.0, t)
        x = x + jnp.where(dep, 0.0, t) * z
        lam = jnp.where(W, lam - t * r, lam)
        lp_eff = lp_eff + t
        onehot_p = jnp.arange(nc) == p_eff
        onehot_j = jnp.arange(nc) == j
        W_full = W | onehot_p
        lam_full = jnp.where(onehot_p, lp_eff, lam)
        W_part = W & ~onehot_j
        lam_part = jnp.where(onehot_j, 0.0, lam)
        keep = stop
        W = jnp.where(keep, W, jnp.where(full, W_full, W_part))
        lam = jnp.where(keep, lam, jnp.where(full, lam_full, lam_part))
        p = jnp.where(keep | full, -1, p_eff)
        lp = jnp.where(full, 0.0, lp_eff)
        return x, W, lam, p, lp, stop, stuck & ~optimal, it + 1

    def cond(st):
        return ~st[5] & (st[7] < max_steps)

    st = (x0, jnp.zeros(nc, bool), jnp.zeros(nc, dt), jnp.asarray(-1), jnp.zeros((), dt),
          ~run, jnp.zeros((), bool), jnp.asarray(0))
    x, W, lam, _, _, _, infeas, _ = jax.lax.while_loop(cond, body, st)
    return x, W, jnp.where(W, jnp.maximum(lam, 0.0), 0.0), infeas


def min_norm_slack(A, b, lo, hi, run, max_steps: int):
    """Wolfe's nearest point of Q = {-(A u + b) + p : u in [lo, hi], p in [0, R]}.

    R_j = max(0, max_box(a_j u + b_j)) is large enough that the nearest point
    of Q equals the nearest point of {-(A u + b)} + R^k_+, i.e. the unique
    least-squares slack s* = min_u ||max(0, -(A u + b))||.

    Returns:
        s* (k,) >= 0.
    """
    k, _ = A.shape
    dt = A.dtype
    eps = jnp.finfo(dt).eps
    R = jnp.maximum(0.0, jnp.sum(jnp.maximum(A * lo, A * hi), axis=1) + b)
    n = k + 1

    def lmo(x):
        g = A.T @ x
        u = jnp.where(g > 0, hi, lo)
        return -(A @ u + b) + jnp.where(x < 0, R, 0.0)

    def affine_min(P, mask):
        # min ||P^T a|| s.t. sum(a) = 1 on the mask: bordered Gram system.
        G = jnp.where(mask[:, None] & mask[None, :], P @ P.T, 0.0)
        G = G + jnp.diag(jnp.where(mask, 0.0, 1.0))
        K = jnp.block([[G, mask[:, None].astype(dt)], [mask[None, :].astype(dt),
                                                       jnp.zeros((1, 1), dt)]])
        rhs = jnp.concatenate([jnp.zeros(n, dt), jnp.ones(1, dt)])
        sol = jnp.linalg.solve(K, rhs)
        sol = sol + jnp.linalg.solve(K, rhs - K @ sol)
        return jnp.where(mask, sol[:n], 0.0)

    def body(st):
        P, mask, wts, x, minor, done, it = st
        mask_prev, wts_prev = mask, wts
        scale = jnp.maximum(jnp.max(jnp.where(mask[:, None], P * P, 0.0)), 1.0)
        size = jnp.sqrt(scale)
        # Major step: add the LMO vertex unless x is already optimal. Wolfe's
        # gap x.(x - v) is computed to about eps |x| |P|: a tolerance of
        # eps |P|^2 alone stopped float32 runs with ||s*|| ~ 1e-2 at 60%
        # excess slack, so it is taken relative to |x| |P|. Rounding can
        # then keep the gap above it; a vertex already in the corral, a full
        # corral, or a step that does not decrease ||x|| ends the run too.
        v = lmo(x)
        gap_ok = x @ x - x @ v <= 64 * eps * size * (jnp.sqrt(x @ x) + 64 * eps * size)
        dup = jnp.any(mask & (jnp.sum((P - v[None, :]) ** 2, axis=1) <= (64 * eps * size) ** 2))
        converged = gap_ok | dup | jnp.all(mask)
        slot = jnp.argmin(mask)
        P_maj = jnp.where((jnp.arange(n) == slot)[:, None], v[None, :], P)
        mask_maj = mask | (jnp.arange(n) == slot)
        P = jnp.where(minor, P, P_maj)
        mask = jnp.where(minor, mask, mask_maj)
        done = ~minor & converged
        # Minor step: move towards the affine minimiser, dropping points.
        alpha = affine_min(P, mask)
        inside = jnp.all(jnp.where(mask, alpha > eps, True))
        ratio = jnp.where(mask & (alpha <= eps), wts / jnp.where(wts - alpha > 0,
                                                                 wts - alpha, 1.0), jnp.inf)
        theta = jnp.where(inside, 1.0, jnp.clip(jnp.min(ratio), 0.0, 1.0))
        new_w = jnp.where(mask, (1 - theta) * wts + theta * alpha, 0.0)
        drop = mask & ~inside & (new_w <= eps)
        new_mask = mask & ~drop
        new_w = jnp.where(new_mask, new_w, 0.0)
        new_w = new_w / jnp.sum(new_w)
        x_new = P.T @ new_w
        # A drop with theta = 0 leaves x in place up to rounding: not a stall.
        grew = x_new @ x_new > (1 + 64 * eps) * (x @ x) + (64 * eps * size) ** 2
        stalled = ~jnp.all(jnp.isfinite(x_new)) | grew
        done = done | stalled
        wts = jnp.where(done, wts_prev, new_w)
        mask = jnp.where(done, mask_prev, new_mask)
        x = jnp.where(done, x, x_new)
        return P, mask, wts, x, ~inside & ~done, done, it + 1

    v0 = lmo(jnp.zeros(k, dt))
    P0 = jnp.zeros((n, k), dt).at[0].set(v0)
    mask0 = jnp.arange(n) == 0
    st = (P0, mask0, mask0.astype(dt), v0, jnp.zeros((), bool), ~run, jnp.asarray(0))
    st = jax.lax.while_loop(lambda s: ~s[5] & (s[6] < max_steps), body, st)
    return jnp.maximum(st[3], 0.0)
