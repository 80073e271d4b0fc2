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
            ``dsrl_jax.rows.sampled``), so the zero-order-hold plant
            keeps ``h >= 0`` and not only its continuous-time model. False
            gives the paper's continuous-time row.
        cone_nappes: 1 (the default) keeps the cone's upper nappe only,
            ``h = z_r |z_r| - cot^2(delta) ||r_xy||^2`` (r relative to the
            apex): the paper's sign above the apex, negative everywhere below
            it (below the landing site is below the ground), continuously
            differentiable, still one row. 2 is
            the paper's barrier ``r^T M_gs r``, a double cone: below the apex
            its mirrored lower nappe has ``h >= 0`` again, so a drone that
            slips past the apex falls unbraked and counts as safe.
    """

    cone_half_angle: float = math.pi / 4
    gravity: float = 9.81
    goal: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cone_apex_depth: float = 0.0
    distance_weight: float = 0.1
    distance_power: float = 2.0
    discrete_time_margin: bool = True
    cone_nappes: int = 1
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
        if isinstance(self.cone_nappes, bool) or self.cone_nappes not in (1, 2):
            raise ValueError(f"cone_nappes must be 1 or 2, got {self.cone_nappes!r}")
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
        if self.config.cone_nappes == 1:
            # z|z| for z^2: the upper nappe's h, and h < 0 below the apex.
            return (r[2] * jnp.abs(r[2]) + m_gs[0, 0] * (r[0] ** 2 + r[1] ** 2))[None]
        return (r @ m_gs @ r)[None]

    @property
    def relative_degrees(self) -> tuple[int, ...]:
        return (self._degree,)

    def goal_distance(self, x):
        return jnp.linalg.norm(x[:3] - jnp.asarray(self.config.goal, x.dtype))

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


# How the robust rows of an env with control-matrix uncertainty take the
# worst case over the ball (``QuadGainConfig.robust_inner``).
ROBUST_INNER = ("cube", "linearised")


@dataclasses.dataclass(frozen=True)
class QuadGainConfig(QuadConfig):
    """``quad`` whose thrust gains are uncertain: ``r' = (1 + w) * v - g e_z``.

    w (3,) is each axis's thrust-gain deviation from 1 (dimensionless, e.g. a
    mass or motor constant known to within a few percent), so the ambiguity
    ball, the learned omega and the evaluation's shifts are in units of gain.
    The disturbance multiplies the action: the rows' normal a depends on w,
    and the robust rows' worst case over the ball depends on the action
    (``dsrl_jax.rows.robust``).

    Attributes:
        robust_inner: how the ``robust`` shield takes the rows' worst case
            over the ball. ``"cube"``: the rows at the vertices of the cube of
            half-width rho around the centre, which contains the ball (four:
            the vertical gain's face is fixed, ``rows.robust.cube_vertices``);
            the rows are affine in w, so a satisfied set of them is a proof for
            every w in the ball. ``"linearised"``:
            one row per barrier at the worst w for the policy's proposal (the
            per-state linearisation; no proof for the corrected action).
    """

    rho: float = 0.05
    disturbance_std: tuple[float, ...] = (0.01, 0.01, 0.01)
    robust_inner: str = "cube"

    def __post_init__(self):
        super().__post_init__()
        if self.robust_inner not in ROBUST_INNER:
            raise ValueError(f"robust_inner must be one of {', '.join(ROBUST_INNER)}, got "
                             f"{self.robust_inner!r}")
        # Every gain in the ball (and the prior's 4-sigma range) must stay
        # positive: a non-positive gain reverses or cancels the thrust.
        worst = max(abs(m) + self.rho + 4 * s
                    for m, s in zip(self.disturbance_mean, self.disturbance_std, strict=True))
        if not worst < 1:
            raise ValueError(f"thrust gains must stay positive: |disturbance_mean| + rho + "
                             f"4 disturbance_std reaches {worst:.3g} >= 1")


class QuadGain(Quad):
    """``quad`` with uncertain per-axis thrust gains: ``r' = (1 + w) * v - g e_z``."""

    name = "quad_gain"
    config_cls = QuadGainConfig
    control_uncertain = True
    # dphi/dw_z = (dh/dz) u_z: dh/dz is fixed by the state and u_z >= action_low[2] > 0
    # (checked by QuadConfig).
    sign_fixed_dims = (2,)

    def disturbed_dynamics(self, x, w):
        f, g = self.dynamics(x)
        return f, g * (1.0 + w)[None, :]

    def transition(self, x, u, w):
        """The exact step of the gain-scaled velocity (constant over the step)."""
        self._check_action(u)
        f, g = self.disturbed_dynamics(x, w)
        return x + self.config.dt * (f + g @ u)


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
    written for the zero-order-hold step (True, ``dsrl_jax.rows.sampled``:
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
        if self.discrete_time_margin and max(self.kappas) * self.dt > 1:
            # The sampled-data rows prove h(x+) >= (1 - k dt) h(x): a bound, and
            # the margin's worst case, only for k dt <= 1 (docs/method.md).
            raise ValueError(f"kappa * dt must be <= 1 for the sampled-data rows, got "
                             f"kappa {self.kappa} with dt {self.dt}")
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
