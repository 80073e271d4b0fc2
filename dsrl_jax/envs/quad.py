"""Heading-locked quadcopter landing inside a glide-slope cone (paper eq.
Quadkinematics and the cone constraint ``r^T M_gs r >= 0``).

The paper commands pitch, roll and total thrust (theta, phi, T); its velocity
``T (sin th, cos th sin ph, cos th cos ph) - g e_z`` is not affine in those.
The shield therefore works on the thrust vector
``v = T (sin th, cos th sin ph, cos th cos ph)``, in which the system is
control-affine; ``thrust_to_attitude`` maps a rectified ``v`` back to the
commands. A box ``|v_x|, |v_y| <= c``, ``v_z in [a, b]`` (a > 0) keeps
``|phi| <= atan(c / a)``, ``|theta| <= atan(c / a)`` and
``a <= T <= sqrt(2 c^2 + b^2)``; see docs/method.md.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from dsrl_jax.cbf import split_kappa
from dsrl_jax.envs.base import ControlAffineEnv, EnvConfig, distance_term


def thrust_to_attitude(v: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pitch, roll and total thrust ``(theta, phi, T)`` producing thrust vector v."""
    thrust = jnp.linalg.norm(v)
    theta = jnp.arcsin(jnp.clip(v[0] / thrust, -1.0, 1.0))
    phi = jnp.arctan2(v[1], v[2])
    return theta, phi, thrust


def attitude_to_thrust(theta: jax.Array, phi: jax.Array, thrust: jax.Array) -> jax.Array:
    """Thrust vector of paper eq. Quadkinematics for pitch, roll and thrust."""
    return thrust * jnp.stack(
        [jnp.sin(theta), jnp.cos(theta) * jnp.sin(phi), jnp.cos(theta) * jnp.cos(phi)]
    )


def glide_slope_matrix(half_angle: float) -> jax.Array:
    """``M_gs = diag(-cot^2 delta, -cot^2 delta, 1)`` of the paper."""
    c2 = 1.0 / math.tan(half_angle) ** 2
    return jnp.diag(jnp.array([-c2, -c2, 1.0], dtype=jnp.float32))


@dataclasses.dataclass(frozen=True)
class QuadConfig(EnvConfig):
    """Glide-slope landing. The cone's apex is the landing site (the origin).

    Attributes:
        cone_half_angle: delta in radians, measured from the vertical axis;
            safe iff ``z >= cot(delta) * ||(x, y)||`` (for z >= 0).
        gravity: g in m/s^2.
        goal: landing site (x, y, z); the paper's x_f.
        cone_apex_depth: how far below the landing site the cone's apex lies.
            0 is the paper's cone (apex at the landing site, on the barrier's
            boundary, where dh/dx vanishes); a positive depth puts the landing
            site strictly inside the cone, as glide slopes are usually drawn.
        distance_weight: scale of ``R = -||r - r_f||^2`` (the paper's reward
            times this weight, which only rescales the critic's targets).
        distance_power: exponent of the goal distance in the reward; 2 is the
            paper's ``||r - r_f||^2``, 1 keeps a non-vanishing pull at the goal.
        discrete_time_margin: tighten the first-order quad's row by the exact
            bound on the step's second-order term (see
            ``Quad.discretisation_margin``), so the zero-order-hold plant
            keeps ``h >= 0`` and not only its continuous-time model. False
            gives the paper's continuous-time row.
    """

    cone_half_angle: float = math.pi / 4
    gravity: float = 9.81
    goal: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cone_apex_depth: float = 0.0
    distance_weight: float = 0.1
    distance_power: float = 2.0
    discrete_time_margin: bool = True
    start: tuple[float, ...] = (5.0, 0.0, 6.0)
    start_spread: tuple[float, ...] = (0.2, 0.2, 0.2)
    goal_tolerance: float = 0.3
    action_low: tuple[float, ...] = (-2.0, -2.0, 9.81 - 3.0)
    action_high: tuple[float, ...] = (2.0, 2.0, 9.81 + 3.0)
    disturbance_mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    disturbance_std: tuple[float, ...] = (0.03, 0.03, 0.03)
    shift_dims: tuple[int, ...] = (0, 1, 2)
    state_size: int = dataclasses.field(default=3, init=False, repr=False)
    action_size: int = dataclasses.field(default=3, init=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        if not 0 < self.cone_half_angle < math.pi / 2:
            raise ValueError(
                f"cone_half_angle must lie in (0, pi/2) radians, got {self.cone_half_angle}"
            )
        if self.gravity <= 0 or self.distance_weight <= 0:
            raise ValueError("gravity and distance_weight must be > 0")
        if not self.distance_power > 0:
            raise ValueError(f"distance_power must be > 0, got {self.distance_power}")
        if self.action_low[2] <= 0:
            raise ValueError("the vertical thrust bound action_low[2] must be > 0")
        if not self.cone_apex_depth >= 0:
            raise ValueError(f"cone_apex_depth must be >= 0, got {self.cone_apex_depth}")
        # The start box must lie inside the cone: its lowest, widest corner.
        px, py, pz = (s - a for s, a in zip(self.start[:3], self.apex, strict=True))
        sx, sy, sz = self.start_spread[:3]
        r_max = math.hypot(abs(px) + sx, abs(py) + sy)
        if pz - sz <= r_max / math.tan(self.cone_half_angle):
            raise ValueError(
                f"start {self.start[:3]} (spread {self.start_spread[:3]}) reaches outside "
                f"the glide-slope cone of half-angle {self.cone_half_angle}"
            )


    @property
    def apex(self) -> tuple[float, float, float]:
        """The glide-slope cone's apex: ``cone_apex_depth`` below the goal."""
        gx, gy, gz = self.goal
        return (gx, gy, gz - self.cone_apex_depth)


class _QuadBase(ControlAffineEnv):
    config: QuadConfig

    def barriers(self, x: jax.Array) -> jax.Array:
        r = x[:3] - jnp.asarray(self.config.apex, x.dtype)
        m_gs = glide_slope_matrix(self.config.cone_half_angle).astype(x.dtype)
        return (r @ m_gs @ r)[None]

    @property
    def relative_degrees(self) -> tuple[int, ...]:
        return (self._degree,)

    def goal_distance(self, x):
        return jnp.linalg.norm(x[:3] - jnp.asarray(self.config.goal, x.dtype))

    @property
    def _cot2(self) -> float:
        """cot^2(delta): the cone's lateral weight in M_gs, which the bounds reuse."""
        return 1.0 / math.tan(self.config.cone_half_angle) ** 2

    def _gravity(self, dtype) -> jax.Array:
        return jnp.array([0.0, 0.0, -self.config.gravity], dtype)

    def _cost(self, x):
        c = self.config
        offset = x[:3] - jnp.asarray(c.goal, x.dtype)
        return c.distance_weight * distance_term(offset, c.distance_power)


class Quad(_QuadBase):
    """Paper eq. Quadkinematics in thrust-vector form: ``r' = v - g e_z + w``."""

    name = "quad"
    config_cls = QuadConfig
    _degree = 1

    def dynamics(self, x):
        return self._gravity(x.dtype), jnp.eye(3, dtype=x.dtype)

    def observation(self, x):
        return x[:3] - jnp.asarray(self.config.goal, x.dtype)

    def reward(self, x, u, x_next):
        return -self._cost(x_next)

    def discretisation_margin(self, x, omega, radius=0.0, kappa=None):
        """``dt cot^2(delta) max ||d_xy||^2`` over the action box.

        The velocity ``d = u - g e_z + w`` is constant over a step, so the
        step is exact, ``r+ = r + dt d``, and for ``h = r^T M r``:
        ``h(r+) = h + dt 2 r^T M d + dt^2 d^T M d`` with
        ``d^T M d >= -cot^2(delta) ||d_xy||^2``. A row
        ``2 r^T M d + k1 h >= dt cot^2(delta) max ||d_xy||^2`` therefore gives
        ``h(r+) >= (1 - k1 dt) h``. The maximum over the box is per
        component, ``max(|lo_i + w_i|, |hi_i + w_i|) + radius``.
        """
        del x, kappa
        c = self.config
        if not c.discrete_time_margin:
            return jnp.zeros((1,), omega.dtype)
        lo = jnp.asarray(c.action_low[:2], omega.dtype) + omega[:2]
        hi = jnp.asarray(c.action_high[:2], omega.dtype) + omega[:2]
        reach = jnp.maximum(jnp.abs(lo), jnp.abs(hi)) + radius
        cot2 = self._cot2
        return (c.dt * cot2 * jnp.sum(reach**2))[None]


@dataclasses.dataclass(frozen=True)
class Quad2Config(QuadConfig):
    """Double-integrator quadcopter, state (r, r'), thrust-vector acceleration.

    Attributes:
        velocity_weight: weight of ``-||r'||^2`` (learning to touch down slowly).
        lateral_lookahead: seconds L of lateral coasting the sampled-data
            barrier looks ahead: ``psi~`` loses ``L cot^2(delta) ||d_xy||^2``
            (d = v + w_p, the position rate),
            so fast lateral motion needs room to brake and the row may
            brake laterally (0: one step only; see docs/method.md).

    The inherited ``discrete_time_margin`` switches between the HOCBF row
    written for the zero-order-hold step (True, ``Quad2.sampled_data_rows``:
    a satisfied row keeps h >= 0 on the sampled plant) and the paper's
    continuous-time HOCBF row (False), which the step can cross.
    """

    start: tuple[float, ...] = (5.0, 0.0, 6.0, 0.0, 0.0, 0.0)
    start_spread: tuple[float, ...] = (0.2, 0.2, 0.2, 0.0, 0.0, 0.0)
    disturbance_mean: tuple[float, ...] = (0.0,) * 6
    disturbance_std: tuple[float, ...] = (0.0, 0.0, 0.0, 0.03, 0.03, 0.03)
    shift_dims: tuple[int, ...] = (3, 4, 5)
    ambiguity_dims: tuple[int, ...] | None = (3, 4, 5)  # forces only; r' = v is exact
    kappa: float | tuple[float, float] = (1.0, 1.0)
    velocity_weight: float = 0.05
    lateral_lookahead: float = 0.5
    state_size: int = dataclasses.field(default=6, init=False, repr=False)
    action_size: int = dataclasses.field(default=3, init=False, repr=False)


    def __post_init__(self):
        super().__post_init__()
        if not self.lateral_lookahead >= 0:
            raise ValueError(f"lateral_lookahead must be >= 0, got {self.lateral_lookahead}")


class Quad2(_QuadBase):
    """Physical version: ``r'' = v - g e_z + w``; the cone has relative degree 2."""

    name = "quad2"
    config_cls = Quad2Config
    _degree = 2

    def dynamics(self, x):
        f = jnp.concatenate([x[3:6], self._gravity(x.dtype)])
        g = jnp.concatenate([jnp.zeros((3, 3), x.dtype), jnp.eye(3, dtype=x.dtype)])
        return f, g

    def observation(self, x):
        return jnp.concatenate([x[:3] - jnp.asarray(self.config.goal, x.dtype), x[3:6]])

    def reward(self, x, u, x_next):
        return -self._cost(x_next) - self.config.velocity_weight * jnp.sum(x_next[3:6] ** 2)

    # ----- the HOCBF of the sampled plant (docs/method.md, "quad2") ---------
    # Over a step the acceleration a = u - g e_z + w_v is constant, so with
    # d = v + w_p the step is exact: r+ = r + dt d + dt^2 a / 2, d+ = d + dt a.
    # The intermediate barrier is the coasting one,
    #   psi(x) = [h(r + dt d) - (1 - k1 dt) h(r)] / dt,
    # tightened to  psi~ = psi - dt R ||M (r + dt d)|| - c  with R >= ||a||
    # over the box and c = dt^3 cot^2 A_xy / 4: then psi~(x) >= 0 implies
    # h(r+) >= (1 - k1 dt) h(r) for every admissible a. The row asks
    # psi~(x+) >= (1 - k2 dt) psi~(x); it is linear in a up to terms in
    # a^T M a and ||M a|| that the margin bounds. Both steps are exact
    # inequalities, so a satisfied row with the true w keeps h >= 0.

    def _accel_reach(self, omega, radius):
        """(R, A_xy): bounds on ||a|| and ||a_xy||^2 over the action box for
        every disturbance within ``radius`` of ``omega``."""
        c = self.config
        offset = omega[3:6] + self._gravity(omega.dtype)  # a = u + offset
        lo = jnp.asarray(c.action_low, omega.dtype) + offset
        hi = jnp.asarray(c.action_high, omega.dtype) + offset
        reach = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
        accel = jnp.linalg.norm(reach) + radius
        lateral = (jnp.linalg.norm(reach[:2]) + radius) ** 2
        return accel, lateral

    def _sampled_terms(self, x, omega):
        c = self.config
        r = x[:3] - jnp.asarray(c.apex, x.dtype)
        d = x[3:6] + omega[:3]
        m_gs = glide_slope_matrix(c.cone_half_angle).astype(x.dtype)
        return r, d, m_gs

    def sampled_data_rows(self, x, omega, kappa):
        c = self.config
        if not c.discrete_time_margin:
            return None
        k1, k2 = split_kappa(kappa)
        tau = c.dt
        r, d, m_gs = self._sampled_terms(x, omega)
        h, r_m_d, d_m_d = r @ m_gs @ r, r @ m_gs @ d, d @ m_gs @ d
        # [psi(x+) - (1 - k2 dt) psi(x)] / dt with h quadratic, expanded by
        # hand: forming h(r + 2 dt d) - 2 h(r + dt d) + h(r) in float32 and
        # dividing by dt^2 would lose about eps |h| / dt^2 to cancellation.
        coeff = m_gs @ ((2.0 + k1 * tau) * r + (5.0 + k1 * tau) * tau * d)
        # The lookahead term -L cot^2 ||d_xy||^2 of psi~: its change over the
        # step is linear in a (lateral braking) up to L cot^2 dt ||a_xy||^2.
        braking = c.lateral_lookahead * self._cot2
        d_xy = d.at[2].set(0.0)
        coeff = coeff - 2.0 * braking * d_xy
        accel_offset = omega[3:6] + self._gravity(x.dtype)  # a = u + offset
        b = (k1 * k2 * h + 2.0 * (k1 + k2) * r_m_d + (2.0 + (k1 + k2) * tau) * d_m_d
             - k2 * braking * (d_xy @ d_xy) + coeff @ accel_offset)
        return coeff[None, :], b[None]

    def discretisation_margin(self, x, omega, radius=0.0, kappa=None):
        """The terms of the sampled-data row that are not linear in a.

        ``R (||M p2|| - (1 - k2 dt) ||M p1||)`` (the tightening of psi~ at
        the next and this step, p1 = r + dt d, p2 = r + 2 dt d),
        ``dt^2 (2 + k1 dt / 4) cot^2 A_xy`` (a^T M a >= -cot^2 ||a_xy||^2),
        ``1.5 dt^2 ||M|| R^2`` (the step's change of ||M p1||) and ``k2 c``.
        Zero when ``discrete_time_margin`` is off.
        """
        c = self.config
        if not c.discrete_time_margin:
            return jnp.zeros((1,), omega.dtype)
        k1, k2 = split_kappa(c.kappa if kappa is None else kappa)
        tau = c.dt
        r, d, m_gs = self._sampled_terms(x, omega)
        accel, lateral = self._accel_reach(omega, radius)
        cot2 = self._cot2
        m_norm = max(cot2, 1.0)
        p1, p2 = r + tau * d, r + 2.0 * tau * d
        corner = tau**3 * cot2 * lateral / 4.0
        margin = (accel * (distance_term(m_gs @ p2, 1.0) - (1.0 - k2 * tau)
                           * distance_term(m_gs @ p1, 1.0))
                  + tau**2 * (2.0 + k1 * tau / 4.0) * cot2 * lateral
                  + 1.5 * tau**2 * m_norm * accel**2
                  + k2 * corner
                  + c.lateral_lookahead * cot2 * tau * lateral)
        return margin[None]

    def sampled_barrier(self, x, omega, radius=0.0, kappa=None):
        """``psi~(x)``: the intermediate barrier the sampled-data row keeps >= 0."""
        c = self.config
        k1, _ = split_kappa(c.kappa if kappa is None else kappa)
        tau = c.dt
        r, d, m_gs = self._sampled_terms(x, omega)
        accel, lateral = self._accel_reach(omega, radius)
        cot2 = self._cot2
        psi = k1 * (r @ m_gs @ r) + 2.0 * (r @ m_gs @ d) + tau * (d @ m_gs @ d)
        return (psi - tau * accel * distance_term(m_gs @ (r + tau * d), 1.0)
                - tau**3 * cot2 * lateral / 4.0
                - c.lateral_lookahead * cot2 * (d[0] ** 2 + d[1] ** 2))
