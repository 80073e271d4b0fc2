"""Rows tightened to their worst case over the ambiguity ball (the ``robust``
shield; beyond the paper)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dsrl_jax import ball
from dsrl_jax.rows import sampled
from dsrl_jax.rows.rows import unmargined_rows


def robust_rows(env, x, center, kappa, rho, inner_steps: int = 8):
    """Rows tightened to their worst case over ``||w - center|| <= rho``.

    The ball is restricted to ``env.config.ambiguity_dims`` (all components by
    default). Relative degree 1: the row's ``b`` is affine in w and ``A`` does
    not depend on it, so ``inf_w b_j(w) = b_j(center) - rho ||db_j/dw||``
    exactly. Relative degree 2: ``b_j`` is quadratic in w; ``inner_steps``
    projected (normalised) gradient-descent steps on each ``b_j`` from the
    first-order worst point are exact for the affine part and a local
    minimiser otherwise, and the row takes the smaller of that and the
    linearised bound. ``A`` does not depend on w for the shipped envs with
    their default ambiguity sets (quad2's sampled-data ``A`` depends on the
    position-rate components w_p, outside its default set); otherwise the rows
    use ``A`` at the per-row worst w, and the margin taken at the centre's
    position rate is then not a proven bound.
    """
    ball.check_rho(rho)
    degrees = tuple(env.relative_degrees)
    # The margin is not affine in w; it is taken at its own worst case over the
    # ball and subtracted at the end.
    margin = sampled.margin(env, x, center, rho, kappa=kappa)
    A_c, b_c = unmargined_rows(env, x, center, kappa)
    row_b = lambda w: unmargined_rows(env, x, w, kappa)[1]  # noqa: E731
    # Only the ambiguity set's components of w can move.
    mask = env.ambiguity_mask.astype(center.dtype)
    jac = jax.jacfwd(row_b)(center) * mask  # (k, n)
    gnorm = jnp.linalg.norm(jac, axis=-1)
    safe = jnp.where(gnorm > 0, gnorm, 1.0)
    worst = center[None, :] - rho * jac / safe[:, None]  # first-order worst per row
    if all(r == 1 for r in degrees):
        return A_c, b_c - rho * gnorm - margin

    def refine(j, w_j):
        def body(_, w):
            g = jax.grad(lambda w_: row_b(w_)[j])(w) * mask
            return ball.projected_step(w, ball.normalized(-g), center, rho, rho / 4.0)

        return jax.lax.fori_loop(0, inner_steps, body, w_j)

    k = len(degrees)
    worst = jax.vmap(refine)(jnp.arange(k), worst)
    rows_at = jax.vmap(lambda j, w: tuple(r[j] for r in unmargined_rows(env, x, w, kappa)))
    A_w, b_w = rows_at(jnp.arange(k), worst)
    first_order = b_c - rho * gnorm
    is_one = jnp.asarray([r == 1 for r in degrees])
    b = jnp.where(is_one, first_order, jnp.minimum(b_w, first_order))
    A = jnp.where(is_one[:, None], A_c, A_w)
    return A, b - margin
