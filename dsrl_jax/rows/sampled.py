"""Rows of the sampled (zero-order-hold) plant, and the margins they leave out.

The continuous-time rows (``rows.cbf``) hold the CBF condition at the sampling
instant only, but the plant is stepped with u and w held over ``dt``: the
step's higher-order terms can cross ``h = 0`` while the row holds. For the
shipped systems whose step can be bounded, this module gives

- ``sampled_rows(env, x, omega, kappa)``: rows written for the step itself
  (dubins2, quad2), or None (the continuous rows then apply);
- ``margin(env, x, omega, rho, kappa)``: the amount (k,) subtracted from the
  rows' b, a bound on what the rows leave out, widened to every disturbance
  within ``rho`` of ``omega`` (the robust shield); zero where none is known;
- ``sampled_barrier(env, x, omega, rho, kappa)``: the intermediate barrier
  psi~ that the relative-degree-2 sampled rows keep >= 0.

With the rows' disturbance equal to the true one, a satisfied row implies
``h(x_{k+1}) >= (1 - k1 dt) h(x_k)`` on the sampled plant (docs/method.md).
``b`` of a sampled row is the part that is exact in omega (the robust rows
minimise it over the ball); the margin is the rest. An env adds its own by
``register(name, rows=..., margin=..., barrier=...)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dsrl_jax.envs.base import distance_term
from dsrl_jax.envs.dubins import rotation
from dsrl_jax.envs.quad import glide_slope_matrix
from dsrl_jax.rows.cbf import split_kappa


class SampledData(NamedTuple):
    """One env's sampled-data pieces (None where it has none)."""

    rows: object = None
    margin: object = None
    barrier: object = None


_REGISTRY: dict[str, SampledData] = {}


def register(name: str, rows=None, margin=None, barrier=None) -> None:
    """Give env ``name`` sampled-data rows, a margin and/or its barrier psi~."""
    _REGISTRY[name] = SampledData(rows, margin, barrier)


def _enabled(env) -> bool:
    return bool(getattr(env.config, "discrete_time_margin", False))


def has_rows(env) -> bool:
    """Whether ``sampled_rows`` gives ``env`` rows of its own (else None)."""
    return _REGISTRY.get(env.name, SampledData()).rows is not None and _enabled(env)


def sampled_rows(env, x, omega, kappa):
    """Rows ``(A, b)`` of the sampled plant, or None (use the continuous rows)."""
    fn = _REGISTRY.get(env.name, SampledData()).rows
    if fn is None or not _enabled(env):
        return None
    return fn(env, x, omega, kappa)


def margin(env, x, omega, rho=0.0, kappa=None) -> jax.Array:
    """Per-barrier bound (k,) on the step's terms the rows leave out (0: none)."""
    fn = _REGISTRY.get(env.name, SampledData()).margin
    if fn is None:
        return jnp.zeros((env.num_barriers,), jnp.float32)
    if not _enabled(env):
        return jnp.zeros((env.num_barriers,), omega.dtype)
    return fn(env, x, omega, rho, env.config.kappa if kappa is None else kappa)


def sampled_barrier(env, x, omega, rho=0.0, kappa=None) -> jax.Array:
    """``psi~(x)`` per barrier: what the relative-degree-2 sampled rows keep >= 0."""
    fn = _REGISTRY.get(env.name, SampledData()).barrier
    if fn is None:
        raise ValueError(f"env {env.name!r} has no sampled-data barrier")
    return fn(env, x, omega, rho, env.config.kappa if kappa is None else kappa)


def _row_norms(v: jax.Array) -> jax.Array:
    """``||v_j||`` of each row with a finite gradient at 0 (sqrt's is inf there);
    sqrt, not ``** 0.5``, whose gradient has other rounding."""
    sq = jnp.sum(v**2, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def _cot2(env) -> float:
    """cot^2(delta): the glide slope's lateral weight in M_gs."""
    return 1.0 / math.tan(env.config.cone_half_angle) ** 2


def _gravity(env, dtype) -> jax.Array:
    return jnp.array([0.0, 0.0, -env.config.gravity], dtype)


# ----- quad: the step is exact, only its second-order term is bounded ---------
def _quad_margin(env, x, omega, rho, kappa):
    """``dt cot^2(delta) max ||d_xy||^2`` over the action box.

    The velocity ``d = u - g e_z + w`` is constant over a step, so the step is
    exact, ``r+ = r + dt d``, and for ``h = r^T M r``:
    ``h(r+) = h + dt 2 r^T M d + dt^2 d^T M d`` with
    ``d^T M d >= -cot^2(delta) ||d_xy||^2``. A row
    ``2 r^T M d + k1 h >= dt cot^2(delta) max ||d_xy||^2`` therefore gives
    ``h(r+) >= (1 - k1 dt) h``. The maximum over the box is per component,
    ``max(|lo_i + w_i|, |hi_i + w_i|) + rho``.

    With one nappe (``cone_nappes = 1``) the vertical part is ``f(z) = z|z|``
    (z above the apex) for ``z^2``. ``f`` is convex for z >= 0, so its
    second-order term is >= 0 while the step stays above the apex, and
    ``f'`` is 2-Lipschitz, so the term is >= -dt^2 d_z^2 always. The step can
    reach below the apex only from ``z < dt R_z``, ``R_z`` the reach of d_z;
    there the margin adds ``dt R_z^2``.
    """
    del kappa
    c = env.config
    lo = jnp.asarray(c.action_low, omega.dtype) - jnp.asarray([0.0, 0.0, c.gravity],
                                                              omega.dtype) + omega
    hi = jnp.asarray(c.action_high, omega.dtype) - jnp.asarray([0.0, 0.0, c.gravity],
                                                               omega.dtype) + omega
    reach = jnp.maximum(jnp.abs(lo), jnp.abs(hi)) + rho
    return _cone_step_margin(env, x, reach)


def _cone_step_margin(env, x, reach):
    """``_quad_margin`` for a bound ``reach`` (3,) on ``|d_i|`` over the box."""
    c = env.config
    out = c.dt * _cot2(env) * jnp.sum(reach[:2] ** 2)
    if c.cone_nappes == 1:
        z = x[2] - jnp.asarray(c.apex[2], x.dtype)
        out = out + jnp.where(z < c.dt * reach[2], c.dt * reach[2] ** 2, 0.0)
    return out[None]


def _quad_gain_margin(env, x, omega, rho, kappa):
    """``_quad_margin`` for ``d = (1 + w) * u - g e_z`` (``envs.quad.QuadGain``).

    Over the box ``|d_i|`` is largest at an end of ``[lo_i, hi_i]`` (d_i is
    affine in u_i), and a gain within ``rho`` of ``1 + w_i`` adds at most
    ``rho max(|lo_i|, |hi_i|)``.
    """
    del kappa
    c = env.config
    lo = jnp.asarray(c.action_low, omega.dtype)
    hi = jnp.asarray(c.action_high, omega.dtype)
    g = jnp.asarray([0.0, 0.0, c.gravity], omega.dtype)
    gain = 1.0 + omega
    reach = (jnp.maximum(jnp.abs(gain * lo - g), jnp.abs(gain * hi - g))
             + rho * jnp.maximum(jnp.abs(lo), jnp.abs(hi)))
    return _cone_step_margin(env, x, reach)


# ----- quad2: the HOCBF of the sampled double integrator ----------------------
# Over a step the acceleration a = u - g e_z + w_v is constant, so with
# d = v + w_p the step is exact: r+ = r + dt d + dt^2 a / 2, d+ = d + dt a.
# The intermediate barrier is the coasting one,
#   psi(x) = [h(r + dt d) - (1 - k1 dt) h(r)] / dt,
# tightened to  psi~ = psi - dt R ||M (r + dt d)|| - c  with R >= ||a||
# over the box and c = dt^3 (cot^2 A_xy + A_z) / 4: then psi~(x) >= 0
# implies h(r+) >= (1 - k1 dt) h(r) for every admissible a. The row asks
# psi~(x+) >= (1 - k2 dt) psi~(x); it is linear in a up to second-order
# terms in a and the change of ||M p||, which the margin bounds. Both steps
# are exact inequalities, so a satisfied row with the true w keeps h >= 0.
#
# h = f(z) - cot^2 ||r_xy||^2 with f(z) = z^2 (the paper's double cone,
# ``cone_nappes = 2``) or f(z) = z|z| (its upper nappe). The lateral part is
# quadratic either way. z|z|'s derivative 2|z| is 2-Lipschitz and has the
# norm of M r's vertical component, so the double cone's first-order terms
# carry over with |z| for z, and its second-order term is within +-eps^2 of
# the double cone's +eps^2 (exactly +eps^2 while the step stays above the
# apex): c adds A_z (a bound on a_z^2), and the row's margin adds the
# vertical second-order terms where the step can reach the apex.
def _quad2_accel_reach(env, omega, rho):
    """(R, A_xy, A_z): bounds on ||a||, ||a_xy||^2 and a_z^2 over the action box
    for every disturbance within ``rho`` of ``omega``."""
    c = env.config
    offset = omega[3:6] + _gravity(env, omega.dtype)  # a = u + offset
    lo = jnp.asarray(c.action_low, omega.dtype) + offset
    hi = jnp.asarray(c.action_high, omega.dtype) + offset
    reach = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    accel = jnp.linalg.norm(reach) + rho
    lateral = (jnp.linalg.norm(reach[:2]) + rho) ** 2
    vertical = (reach[2] + rho) ** 2
    return accel, lateral, vertical


def _quad2_terms(env, x, omega):
    c = env.config
    r = x[:3] - jnp.asarray(c.apex, x.dtype)
    d = x[3:6] + omega[:3]
    m_gs = glide_slope_matrix(c.cone_half_angle).astype(x.dtype)
    return r, d, m_gs


def _vertical_height(env, z):
    """f(z): z^2 (two nappes) or z|z| (one), the vertical part of h."""
    return z * (jnp.abs(z) if env.config.cone_nappes == 1 else z)


def _vertical_slope(env, z0, z1):
    """``(f(z1) - f(z0)) / (z1 - z0)`` without cancellation: ``z0 + z1`` for
    z^2; for z|z|, ``|z0| + |z1|`` for equal signs and
    ``(z0^2 + z1^2) / (|z0| + |z1|)`` across the apex (continuous where the two
    meet, at z0 = 0 or z1 = 0)."""
    if env.config.cone_nappes == 2:
        return z0 + z1
    same = z0 * z1 >= 0
    total = jnp.abs(z0) + jnp.abs(z1)
    return jnp.where(same, total, (z0**2 + z1**2) / jnp.where(same, 1.0, total))


def _vertical_half_derivative(env, z):
    """f'(z) / 2: |z| for z|z| (one nappe), z for z^2 (two)."""
    return jnp.abs(z) if env.config.cone_nappes == 1 else z


def _quad2_vertical(env, z, rate, k1, k2):
    """The vertical part of the sampled row: ``(b_z, coeff_z)`` of
    ``[psi(x+) - (1 - k2 dt) psi(x)] / dt`` with a = 0 and its a_z coefficient.

    With z_j = z + j dt d_z and f_j = f(z_j) the a-free part is
    ``(f_2 - 2 f_1 + f_0) / dt^2 + (k1 + k2) (f_1 - f_0) / dt + k1 k2 f_0``,
    and the a_z coefficient ``((k1 dt - 1) f'(z_1) + 3 f'(z_2)) / 2``. Both are
    written without differences of f (float32 would lose about
    eps f / dt^2 to cancellation).
    """
    tau = env.config.dt
    z1, z2 = z + tau * rate, z + 2.0 * tau * rate
    slope_01 = _vertical_slope(env, z, z1)
    # z1 is the midpoint: one sign for all three iff z and z2 share it, and
    # then the second difference is +-2 d_z^2 exactly (+ always for z^2).
    if env.config.cone_nappes == 2:
        second = 2.0 * rate**2
    else:
        sign = jnp.where(z + z2 >= 0, 1.0, -1.0).astype(z.dtype)
        second = jnp.where(z * z2 >= 0, 2.0 * sign * rate**2,
                           rate * (_vertical_slope(env, z1, z2) - slope_01) / tau)
    b = second + (k1 + k2) * rate * slope_01 + k1 * k2 * _vertical_height(env, z)
    return b, ((k1 * tau - 1.0) * _vertical_half_derivative(env, z1)
               + 3.0 * _vertical_half_derivative(env, z2))


def _quad2_rows(env, x, omega, kappa):
    c = env.config
    k1, k2 = split_kappa(kappa)
    tau = c.dt
    cot2 = _cot2(env)
    r, d, _ = _quad2_terms(env, x, omega)
    r_xy, d_xy = r[:2], d[:2]
    # [psi(x+) - (1 - k2 dt) psi(x)] / dt, expanded by hand: forming
    # h(r + 2 dt d) - 2 h(r + dt d) + h(r) in float32 and dividing by dt^2
    # would lose about eps |h| / dt^2 to cancellation. Lateral part of h:
    # -cot^2 ||r_xy||^2.
    b_xy = -cot2 * (k1 * k2 * (r_xy @ r_xy) + 2.0 * (k1 + k2) * (r_xy @ d_xy)
                    + (2.0 + (k1 + k2) * tau) * (d_xy @ d_xy))
    coeff_xy = -cot2 * ((2.0 + k1 * tau) * r_xy + (5.0 + k1 * tau) * tau * d_xy)
    b_z, coeff_z = _quad2_vertical(env, r[2], d[2], k1, k2)
    # The lookahead term -L cot^2 ||d_xy||^2 of psi~: its change over the step
    # is linear in a (lateral braking) up to L cot^2 dt ||a_xy||^2.
    braking = c.lateral_lookahead * cot2
    coeff = jnp.concatenate([coeff_xy - 2.0 * braking * d_xy, coeff_z[None]])
    accel_offset = omega[3:6] + _gravity(env, x.dtype)  # a = u + offset
    b = b_xy + b_z - k2 * braking * (d_xy @ d_xy) + coeff @ accel_offset
    return coeff[None, :], b[None]


def _quad2_corner(env, lateral, vertical):
    """c of psi~: the step's second-order term of h(r+) below its first-order
    one, ``dt^3 (cot^2 A_xy [+ A_z with one nappe]) / 4``."""
    c = env.config
    bound = _cot2(env) * lateral + (vertical if c.cone_nappes == 1 else 0.0)
    return c.dt**3 * bound / 4.0


def _quad2_margin(env, x, omega, rho, kappa):
    """The terms of the sampled-data row that are not linear in a.

    ``R (||M p2|| - (1 - k2 dt) ||M p1||)`` (the tightening of psi~ at the next
    and this step, p1 = r + dt d, p2 = r + 2 dt d),
    ``dt^2 (2 + k1 dt / 4) cot^2 A_xy`` (the lateral second-order terms),
    ``1.5 dt^2 ||M|| R^2`` (the step's change of ||M p1||) and ``k2 c``; with
    one nappe, ``dt^2 (2.5 - k1 dt / 4) A_z`` where the step from p2 can reach
    the apex (``p2_z < 1.5 dt^2 sqrt(A_z)``): z|z|'s second-order term is
    then only known to within +-eps^2. Above it the vertical terms add at
    least ``dt^2 (2 + k1 dt / 4) a_z^2 >= 0`` (exactly that while the step
    from p1 stays above the apex too), as for the double cone. Both need
    k1 dt <= 1 (``Quad2Config`` refuses more).
    """
    c = env.config
    k1, k2 = split_kappa(kappa)
    tau = c.dt
    r, d, m_gs = _quad2_terms(env, x, omega)
    accel, lateral, vertical = _quad2_accel_reach(env, omega, rho)
    cot2 = _cot2(env)
    m_norm = max(cot2, 1.0)
    p1, p2 = r + tau * d, r + 2.0 * tau * d
    out = (accel * (distance_term(m_gs @ p2, 1.0) - (1.0 - k2 * tau)
                    * distance_term(m_gs @ p1, 1.0))
           + tau**2 * (2.0 + k1 * tau / 4.0) * cot2 * lateral
           + 1.5 * tau**2 * m_norm * accel**2
           + k2 * _quad2_corner(env, lateral, vertical)
           + c.lateral_lookahead * cot2 * tau * lateral)
    if c.cone_nappes == 1:
        near_apex = p2[2] < 1.5 * tau**2 * jnp.sqrt(vertical)
        out = out + jnp.where(near_apex, tau**2 * (2.5 - k1 * tau / 4.0) * vertical, 0.0)
    return out[None]


def _quad2_barrier(env, x, omega, rho, kappa):
    c = env.config
    k1, _ = split_kappa(kappa)
    tau = c.dt
    r, d, m_gs = _quad2_terms(env, x, omega)
    accel, lateral, vertical = _quad2_accel_reach(env, omega, rho)
    cot2 = _cot2(env)
    # psi = k1 h(r) + [h(r + dt d) - h(r)] / dt, lateral and vertical parts.
    r_xy, d_xy = r[:2], d[:2]
    psi = (-cot2 * (k1 * (r_xy @ r_xy) + 2.0 * (r_xy @ d_xy) + tau * (d_xy @ d_xy))
           + k1 * _vertical_height(env, r[2])
           + d[2] * _vertical_slope(env, r[2], r[2] + tau * d[2]))
    return (psi - tau * accel * distance_term(m_gs @ (r + tau * d), 1.0)
            - _quad2_corner(env, lateral, vertical)
            - c.lateral_lookahead * cot2 * (d[0] ** 2 + d[1] ** 2))


# ----- dubins2: the HOCBF of the sampled second-order car ---------------------
# Per obstacle r = p - c, h = |r|^2 - rho_o^2, d = v + w_p. Over a step the
# body-frame command is held but the heading turns, so the world-frame
# acceleration a(t) = R(theta(t)) u + w_v differs from the frozen one
# a = R(theta) u + w_v by at most |theta(t) - theta| U (U = max |u_xy|),
# |theta(t) - theta| <= |w~| t + alpha t^2 / 2 (w~ the turn rate, alpha the
# largest angular acceleration). Hence r+ = r + dt d + dt^2 a / 2 + E_p,
# d+ = d + dt a + E_v with |E_p| <= e_p, |E_v| <= e_v (``_dubins2_errors``).
# The intermediate barrier is the coasting one of quad2 with M = I,
#   psi(x) = [h(r + dt d) - (1 - k1 dt) h(r)] / dt = k1 h + 2 r.d + dt |d|^2,
# tightened to psi~ = psi - beta |r + dt d| with beta = dt R + 2 e_p / dt
# (R >= |a| over the box): psi~(x) >= 0 implies h(r+) >= (1 - k1 dt) h(r)
# for every box action. The row asks psi~(x+) >= (1 - k2 dt) psi~(x): linear
# in the frozen a, the rest (rotation errors, the change of beta |.|) is
# bounded in the margin. |a|^2 >= 0 is dropped (M = I).
def _dubins2_reach(env, x, omega, rho):
    """(U, R, alpha, turn): max |u_xy| over the box, a bound R on the frozen
    world acceleration, the largest |angular acceleration| and |turn rate|,
    for every disturbance within ``rho`` of ``omega``."""
    c = env.config
    lo = jnp.asarray(c.action_low, x.dtype)
    hi = jnp.asarray(c.action_high, x.dtype)
    reach = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    u_xy = jnp.linalg.norm(reach[:2])
    # The force's norm with a finite gradient at a zero force (the prior's
    # mean): linalg.norm's gradient there is NaN.
    nonzero = jnp.sum(omega[3:5] ** 2) > 0
    force = jnp.where(nonzero, jnp.linalg.norm(jnp.where(nonzero, omega[3:5], 1.0)), 0.0)
    accel = u_xy + force + rho
    alpha = jnp.maximum(jnp.abs(lo[2] + omega[5]), jnp.abs(hi[2] + omega[5])) + rho
    turn = jnp.abs(x[5] + omega[2]) + rho
    return u_xy, accel, alpha, turn


def _dubins2_errors(env, u_xy, alpha, turn):
    """(e_p, e_v): bounds on the position and velocity change that the
    heading's turn over one step adds to the frozen-acceleration step."""
    tau = env.config.dt
    e_p = u_xy * (turn * tau**3 / 6.0 + alpha * tau**4 / 24.0)
    e_v = u_xy * (turn * tau**2 / 2.0 + alpha * tau**3 / 6.0)
    return e_p, e_v


def _dubins2_terms(env, x, omega):
    obstacles = jnp.asarray(env.config.obstacles, dtype=x.dtype)
    r = x[:2][None, :] - obstacles[:, :2]  # (k, 2)
    d = x[3:5] + omega[:2]
    h = jnp.sum(r**2, axis=-1) - obstacles[:, 2] ** 2
    return r, d, h


def _dubins2_rows(env, x, omega, kappa):
    k1, k2 = split_kappa(kappa)
    tau = env.config.dt
    r, d, h = _dubins2_terms(env, x, omega)
    # [psi(x+) - (1 - k2 dt) psi(x)] / dt with the frozen acceleration,
    # expanded by hand (no float32 cancellation of h(r + 2 dt d) terms).
    coeff = (2.0 + k1 * tau) * r + (5.0 + k1 * tau) * tau * d  # (k, 2) on a
    b = (k1 * k2 * h + 2.0 * (k1 + k2) * (r @ d) + (2.0 + (k1 + k2) * tau) * (d @ d)
         + coeff @ omega[3:5])
    body = rotation(x[2]).astype(x.dtype)[:2, :]  # a = R(theta)[:2] u + w_v
    return coeff @ body, b


def _dubins2_beta(env, u_xy, accel, alpha, turn):
    tau = env.config.dt
    e_p, _ = _dubins2_errors(env, u_xy, alpha, turn)
    return tau * accel + 2.0 * e_p / tau


def _dubins2_margin(env, x, omega, rho, kappa):
    """What the sampled-data rows leave out, per obstacle (k,).

    With p1 = r + dt d, p2 = r + 2 dt d and beta+ the bound of beta at the
    next state (the turn rate grows by at most dt alpha):
    ``[(2 |k1 p1 + d| + (k1 dt^2 + 2 dt) R) e_p + (2 |p2| + 3 dt^2 R) e_v
    + 2 e_p e_v + beta+ (|p2| + 1.5 dt^2 R + e_p + dt e_v)
    - (1 - k2 dt) beta |p1|] / dt``.
    """
    k1, k2 = split_kappa(kappa)
    tau = env.config.dt
    r, d, _ = _dubins2_terms(env, x, omega)
    u_xy, accel, alpha, turn = _dubins2_reach(env, x, omega, rho)
    e_p, e_v = _dubins2_errors(env, u_xy, alpha, turn)
    beta = _dubins2_beta(env, u_xy, accel, alpha, turn)
    beta_next = _dubins2_beta(env, u_xy, accel, alpha, turn + tau * alpha)
    p1, p2 = r + tau * d, r + 2.0 * tau * d
    n1, n2 = _row_norms(p1), _row_norms(p2)
    errors = ((2.0 * _row_norms(k1 * p1 + d) + (k1 * tau**2 + 2.0 * tau) * accel)
              * e_p + (2.0 * n2 + 3.0 * tau**2 * accel) * e_v + 2.0 * e_p * e_v)
    change = beta_next * (n2 + 1.5 * tau**2 * accel + e_p + tau * e_v) \
        - (1.0 - k2 * tau) * beta * n1
    return (errors + change) / tau


def _dubins2_barrier(env, x, omega, rho, kappa):
    k1, _ = split_kappa(kappa)
    tau = env.config.dt
    r, d, h = _dubins2_terms(env, x, omega)
    psi = k1 * h + 2.0 * (r @ d) + tau * (d @ d)
    beta = _dubins2_beta(env, *_dubins2_reach(env, x, omega, rho))
    return psi - beta * _row_norms(r + tau * d)


register("quad", margin=_quad_margin)
register("quad_gain", margin=_quad_gain_margin)
register("quad2", rows=_quad2_rows, margin=_quad2_margin, barrier=_quad2_barrier)
register("dubins2", rows=_dubins2_rows, margin=_dubins2_margin, barrier=_dubins2_barrier)
