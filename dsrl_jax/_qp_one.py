"""Closed-form projection onto box ∩ one halfspace (private; the k = 1 hot path).

For one row a·u + b >= 0 the dual is one-dimensional: u(λ) = clip(u_ref + λa,
lo, hi) and g(λ) = a·u(λ) + b is continuous, nondecreasing and piecewise
linear with kinks only at the 2m breakpoints where a coordinate of
u_ref + λa crosses lo_i or hi_i. The optimal multiplier is the smallest
λ >= 0 with g(λ) >= 0. We evaluate g at every breakpoint (2m x m work, no
sort and no loop), bracket the root between the last breakpoint with g < 0
and the first with g >= 0, read the box pattern off the bracket's midpoint
and solve the linear equation of that piece exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def solve_one(u_ref: jax.Array, a: jax.Array, b: jax.Array, lo: jax.Array, hi: jax.Array,
              c: jax.Array, far_when_unreached: bool = False):
    """Projects u_ref onto {lo <= u <= hi, a·u + b >= 0}.

    Args:
        u_ref, a, lo, hi: (m,) arrays; b: () scalar.
        c: () power of two with max|c a| in [1/2, 1) (`_qp_kkt.row_scale`).
        far_when_unreached: (static) where the row touches the box only on
            the face that maximises a·u and rounding keeps g < 0 at every
            breakpoint although g(+inf) >= 0, return that face's point with
            the last breakpoint as multiplier (the answer up to rounding)
            instead of the largest float. The k = 1 path keeps the latter
            (the same u; its multiplier says "reached only at infinity").

    Returns:
        (u, lam, feasible): the projection (or the least-violation point when
        the box misses the halfspace), its multiplier and a bool.
    """
    big = jnp.finfo(u_ref.dtype).max
    nz = a != 0
    safe_a = jnp.where(nz, a, 1.0)
    t_lo = jnp.where(nz, (lo - u_ref) / safe_a, 0.0)
    t_hi = jnp.where(nz, (hi - u_ref) / safe_a, 0.0)
    # Finite breakpoints keep (u_ref + t a) free of inf * 0.
    ts = jnp.clip(jnp.concatenate([t_lo, t_hi]), 0.0, big)

    def g(t):
        return a @ jnp.clip(u_ref + t * a, lo, hi) + b

    g0 = g(jnp.zeros((), u_ref.dtype))
    gs = jax.vmap(g)(ts)
    # Best value reachable inside the box: g(+inf). Infeasible iff negative.
    gmax = jnp.sum(jnp.maximum(a * lo, a * hi)) + b
    feasible = gmax >= 0
    t_prev = jnp.max(jnp.where(gs < 0, ts, 0.0))
    t_next = jnp.min(jnp.where(gs >= 0, ts, big))
    t_mid = 0.5 * t_prev + 0.5 * t_next
    w = u_ref + t_mid * a
    free = (w > lo) & (w < hi)
    bound = jnp.clip(w, lo, hi)
    # The slope squares the row: it is formed from c a (exact, max|c a| in
    # [1/2, 1)), so that rows near the ends of the exponent range neither
    # overflow nor underflow; -num / slope is then -(c num) / (c^2 slope) * c,
    # the same number.
    ac = a * c
    slope = jnp.sum(jnp.where(free, ac * ac, 0.0))
    num = (jnp.sum(jnp.where(free, a * u_ref, a * bound)) + b) * c
    lam = jnp.where(slope > 0, -num / jnp.where(slope > 0, slope, 1.0) * c, t_next)
    lam = jnp.clip(lam, t_prev, t_next)
    # Least violation: every coordinate with a_i != 0 goes to the bound that
    # maximises a·u; the others stay at clip(u_ref) (closest such point).
    u_far = jnp.where(a > 0, hi, jnp.where(a < 0, lo, jnp.clip(u_ref, lo, hi)))
    lam_far = jnp.max(ts)
    active = g0 < 0
    on_face = ~feasible
    if far_when_unreached:
        on_face = on_face | (t_next >= big)
    lam = jnp.where(active, jnp.where(on_face, lam_far, lam), 0.0)
    u = jnp.clip(u_ref + lam * a, lo, hi)
    u = jnp.where(active & on_face, u_far, u)
    return u, lam, feasible
