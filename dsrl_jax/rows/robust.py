"""Rows tightened to their worst case over the ambiguity ball (the ``robust``
shield; beyond the paper)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import ball, qp
from dsrl_jax.rows import sampled
from dsrl_jax.rows.rows import unmargined_rows


def robust_rows(env, x, center, kappa, rho, inner_steps: int = 8, u_ref=None):
    """Rows tightened to their worst case over ``||w - center|| <= rho``.

    For an env whose w enters the input matrix (``env.control_uncertain``)
    this is ``control_robust_rows`` (``u_ref``, the policy's proposal, is
    read by its ``linearised`` inner method only).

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
    if env.control_uncertain:
        return control_robust_rows(env, x, center, kappa, rho, u_ref)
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


def _ambiguity_dims(env) -> tuple[int, ...]:
    dims = env.config.ambiguity_dims
    return tuple(range(env.state_size)) if dims is None else tuple(dims)


def cube_vertices(env, x, center, kappa, rho) -> jax.Array:
    """Per barrier, the vertices ``center + rho s`` of the cube around the
    centre on the ambiguity set's components (the cube contains the ball)
    that the rows' minimum over the cube can be at, shape (k, V, n).

    A component in ``env.sign_fixed_dims`` is one whose row gradient
    ``d phi_j / dw_i`` keeps one sign over the action box at every state, so
    the minimum is on the face ``s_i = -sign``: its sign is taken from the
    gradient at the box's midpoint, and only the other components' 2^d'
    sign patterns are enumerated. ``quad_gain``'s vertical gain is one
    (``dphi/dw_z = (dh/dz) u_z``, ``dh/dz`` fixed by the state and
    ``u_z >= action_low[2] > 0``), which
    halves its rows from eight to four.
    """
    dims = _ambiguity_dims(env)
    fixed = [i for i in dims if i in env.sign_fixed_dims]
    free = [i for i in dims if i not in fixed]
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=len(free))))
    steps = np.zeros((len(signs), env.state_size))
    steps[:, free] = signs
    steps = jnp.broadcast_to(jnp.asarray(steps, center.dtype),
                             (env.num_barriers,) + steps.shape)
    if fixed:
        mid = 0.5 * (env.action_low + env.action_high).astype(center.dtype)
        grad = jax.lax.stop_gradient(_value_gradient(env, x, center, kappa, mid))
        face = jnp.where(grad[:, fixed] > 0, -1.0, 1.0).astype(center.dtype)  # (k, |fixed|)
        steps = steps.at[:, :, jnp.asarray(fixed)].set(face[:, None, :])
    return center[None, None, :] + rho * steps


def control_robust_rows(env, x, center, kappa, rho, u_ref=None):
    """Robust rows when w enters the input matrix (``env.control_uncertain``).

    Row j is ``phi_j(w, u) = a_j(w) . u + b_j(w)``, affine in w for such an
    env (``envs.quad.QuadGain``: the gain scales the action). Its infimum
    over the ball is ``phi_j(c, u) - rho ||d phi_j / dw||`` with the gradient
    ``da_j/dw u + db_j/dw``: it depends on the action, so the robust set is a
    second-order cone in u, not a half-space, and has no closed form as rows
    of the QP (``worst_case_values`` evaluates it at a given u).
    ``env.config.robust_inner`` picks the rows that stand in for it:

    - ``cube``: the rows at the vertices of the cube of half-width rho
      (``cube_vertices``). An affine function's minimum over the cube is at a
      vertex and the cube contains the ball, so the rows hold for every w in
      the ball: a proof, at most sqrt(d) times more cautious than the cone
      (``||g||_1 <= sqrt(d) ||g||``). 2^d rows per barrier, halved for each
      component of ``env.sign_fixed_dims``.
    - ``linearised``: per barrier, the row at the worst w for the proposal,
      ``w_j = c - rho g_j / ||g_j||`` with g_j the gradient at ``u_ref``
      (held fixed in the derivative, as an active set is). It is the cone's
      tangent at the proposal: exact where the shield leaves the proposal
      alone, optimistic for an action it moves.

    The margin is taken at its own worst case over the ball, as for the
    additive rows.
    """
    if any(r != 1 for r in env.relative_degrees) or sampled.has_rows(env):
        # The cube's proof and the cone's closed form need rows affine in w:
        # the continuous relative-degree-1 rows of w entering g (and f) linearly.
        raise ValueError(f"{env.name}: robust rows for w in the input matrix need "
                         "continuous relative-degree-1 rows")
    margin = sampled.margin(env, x, center, rho, kappa=kappa)
    inner = env.config.robust_inner
    if inner == "cube":
        vertices = cube_vertices(env, x, center, kappa, rho)  # (k, V, n)
        count = vertices.shape[0] * vertices.shape[1]
        if count > qp.MAX_ROWS:
            raise ValueError(f"robust_inner 'cube' needs {count} rows (up to 2^d per barrier), "
                             f"more than the QP's {qp.MAX_ROWS}; restrict env.ambiguity_dims")

        def row(j, w):
            A, b = unmargined_rows(env, x, w, kappa)
            return A[j], b[j] - margin[j]

        js = jnp.arange(env.num_barriers)
        A, b = jax.vmap(lambda j, ws: jax.vmap(lambda w: row(j, w))(ws))(js, vertices)
        return A.reshape(count, -1), b.reshape(count)
    if u_ref is None:
        raise ValueError("robust_inner 'linearised' needs the policy's proposal u_ref")
    grad = _value_gradient(env, x, center, kappa, u_ref)
    gnorm = jnp.linalg.norm(grad, axis=-1)
    safe = jnp.where(gnorm > 0, gnorm, 1.0)
    # The worst direction is held fixed in the derivative (Danskin): the
    # rows still move with the centre.
    worst = center[None, :] - rho * jax.lax.stop_gradient(grad / safe[:, None])
    rows_at = jax.vmap(lambda j, w: tuple(r[j] for r in unmargined_rows(env, x, w, kappa)))
    A, b = rows_at(jnp.arange(env.num_barriers), worst)
    return A, b - margin


def _value_gradient(env, x, center, kappa, u):
    """``d phi_j / dw`` (k, n) at the centre, on the ambiguity set's components."""
    def value(w):
        A, b = unmargined_rows(env, x, w, kappa)
        return A @ u + b

    return jax.jacfwd(value)(center) * env.ambiguity_mask.astype(center.dtype)


def worst_case_values(env, x, u, center, kappa, rho) -> jax.Array:
    """``min over the ball of phi_j(w, u)`` minus the margin, per barrier (k,):
    exact for rows affine in w (``control_robust_rows``); u is safe for every
    w in the ball iff all are >= 0."""
    A, b = unmargined_rows(env, x, center, kappa)
    grad = _value_gradient(env, x, center, kappa, u)
    margin = sampled.margin(env, x, center, rho, kappa=kappa)
    return A @ u + b - rho * jnp.linalg.norm(grad, axis=-1) - margin
