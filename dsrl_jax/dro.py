"""The Wasserstein ambiguity set and the worst-case disturbance (paper eqs.
DROminmaxnormd, GAupdate and proj).

The prior p0 is represented by samples omega0. The single-level ball
``B = {w : ||w - mean(omega0)|| <= rho_d}`` is where the learned worst-case
disturbance lives; ``project_ball`` is eq. proj and ``ascent_step`` is eq.
GAupdate. ``robust_rows`` is the exact per-state lower-level worst case used
by the ``robust`` shield mode (beyond the paper).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dsrl_jax import cbf
from dsrl_jax.envs.base import components_mask


def project_ball(omega: jax.Array, center: jax.Array, radius) -> jax.Array:
    """Paper eq. proj: ``c + rho_d (w - c) / max(rho_d, ||w - c||)``.

    With ``radius == 0`` the ball is the point ``center``. The norm is
    computed safely so the gradient at ``omega == center`` is finite.
    """
    d = omega - center
    sq = jnp.sum(d**2)
    norm = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    scale = jnp.where(norm > radius, radius / jnp.where(norm > 0, norm, 1.0), 1.0)
    return center + scale * d


def sample_in_ball(key: jax.Array, center: jax.Array, radius, dims=None) -> jax.Array:
    """A uniformly random point of the ball (restricted to ``dims`` if given)."""
    n = center.shape[0]
    mask = components_mask(n, dims)
    k_dir, k_rad = jax.random.split(key)
    direction = jax.random.normal(k_dir, (n,)) * mask
    direction = direction / jnp.maximum(jnp.linalg.norm(direction), 1e-12)
    dim = jnp.sum(mask)
    r = radius * jax.random.uniform(k_rad) ** (1.0 / dim)
    return center + r * direction


def ascent_step(omega, grad, center, radius, lr, normalize: bool = True):
    """Paper eq. GAupdate: ``w <- Proj_B(w + alpha dL/dw)``.

    With ``normalize`` the step is ``alpha * g / ||g||`` (alpha in units of w):
    the same fixed points on the ball's boundary, but a step size that does
    not depend on the reward scale of the environment.
    """
    if normalize:
        # A zero gradient makes no step; a non-finite one stays non-finite (so
        # the trainer's divergence check sees it) instead of becoming no step.
        gnorm = jnp.linalg.norm(grad)
        grad = jnp.where(gnorm == 0, 0.0, grad / jnp.where(gnorm == 0, 1.0, gnorm))
    return project_ball(omega + lr * grad, center, radius)


def radius_estimate(key: jax.Array, rho, std, num_samples: int = 4096) -> jax.Array:
    """Monte-Carlo ball radius rho_d of the paper's set {w : E||w - w0|| <= rho}.

    The paper's single-level set bounds the expected distance of w to the
    prior samples w0 = mean + eps. We approximate it by the ball around the
    mean whose radius r satisfies ``E_{eps, e} ||r e - eps|| = rho`` (e a
    random unit direction), found by bisection on r (the left side grows
    with r). It is 0 when rho is below the prior's own spread E||eps||. The
    default rho_d = rho is exact for mean shifts instead (the W2 distance of
    p0 to its translate by delta is ||delta||); this estimate is the paper's.
    """
    n = jnp.shape(std)[0]
    k1, k2 = jax.random.split(key)
    eps = jax.random.normal(k1, (num_samples, n)) * std
    e = jax.random.normal(k2, (num_samples, n))
    e = e / jnp.linalg.norm(e, axis=-1, keepdims=True)
    mean_distance = lambda r: jnp.mean(jnp.linalg.norm(r * e - eps, axis=-1))  # noqa: E731

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        too_far = mean_distance(mid) > rho
        return jnp.where(too_far, lo, mid), jnp.where(too_far, mid, hi)

    lo, hi = jax.lax.fori_loop(0, 60, bisect, (jnp.zeros(()), jnp.asarray(rho, jnp.float32)))
    return jnp.where(mean_distance(0.0) >= rho, 0.0, 0.5 * (lo + hi))


def robust_rows(env, x, center, kappa, radius, inner_steps: int = 8):
    """Rows tightened to their worst case over ``||w - center|| <= radius``.

    The ball is restricted to ``env.config.ambiguity_dims`` (all components
    by default). Relative degree 1: the row's ``b`` is affine in w and ``A`` does not
    depend on it, so ``inf_w b_j(w) = b_j(center) - radius ||db_j/dw||``
    exactly. Relative degree 2: ``b_j`` is quadratic in w; we take
    ``inner_steps`` projected (normalised) gradient-descent steps on each
    ``b_j`` from the first-order worst point, which is exact for the affine
    part and a local minimiser otherwise. ``A`` does not depend on w for the
    shipped envs with their default ambiguity sets (quad2's sampled-data ``A``
    depends on the position-rate components w_p, outside its default set);
    otherwise the rows use ``A`` at the per-row worst w, and the env's margin
    is taken at the centre's position rate, which is then not a proven bound.
    """
    degrees = tuple(env.relative_degrees)
    # The env's discretisation margin is not affine in w; it is taken at its
    # own worst case over the ball (``radius``) and subtracted at the end.
    margin = env.discretisation_margin(x, center, radius, kappa=kappa)
    A_c, b_c = cbf.unmargined_rows(env, x, center, kappa)
    row_b = lambda w: cbf.unmargined_rows(env, x, w, kappa)[1]  # noqa: E731
    # Only the ambiguity set's components of w can move (env.ambiguity_mask).
    mask = env.ambiguity_mask.astype(center.dtype)
    jac = jax.jacfwd(row_b)(center) * mask  # (k, n)
    gnorm = jnp.linalg.norm(jac, axis=-1)
    safe = jnp.where(gnorm > 0, gnorm, 1.0)
    worst = center[None, :] - radius * jac / safe[:, None]  # first-order worst per row
    if all(r == 1 for r in degrees):
        return A_c, b_c - radius * gnorm - margin

    def refine(j, w_j):
        def body(_, w):
            g = jax.grad(lambda w_: row_b(w_)[j])(w) * mask
            return ascent_step(w, -g, center, radius, radius / 4.0)

        return jax.lax.fori_loop(0, inner_steps, body, w_j)

    k = len(degrees)
    worst = jax.vmap(refine)(jnp.arange(k), worst)
    rows = jax.vmap(lambda j, w: tuple(
        r[j] for r in cbf.unmargined_rows(env, x, w, kappa)))
    A_w, b_w = rows(jnp.arange(k), worst)
    first_order = b_c - radius * gnorm
    # Degree-1 rows: the closed form is exact. Degree-2 rows: the smaller of
    # the refined local minimum and the linearised bound (conservative).
    is_one = jnp.asarray([r == 1 for r in degrees])
    b = jnp.where(is_one, first_order, jnp.minimum(b_w, first_order))
    A = jnp.where(is_one[:, None], A_c, A_w)
    return A, b - margin
