"""First- and second-order Dubins cars among disc obstacles (paper eqs.
dubinskinematics and 2dubinskinematics)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from dsrl_jax.cbf import split_kappa
from dsrl_jax.envs.base import ControlAffineEnv, EnvConfig, distance_term


def _row_norms(v: jax.Array) -> jax.Array:
    """``||v_j||`` of each row, with a finite gradient at 0 (``distance_term``
    norms a whole array; its ``** 0.5`` has other gradient bits than sqrt)."""
    sq = jnp.sum(v**2, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def rotation(theta: jax.Array) -> jax.Array:
    """Body-to-world matrix ``R(theta)`` of eq. dubinskinematics (3x3)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])]
    )


@dataclasses.dataclass(frozen=True)
class DubinsConfig(EnvConfig):
    """Shared geometry and reward of the Dubins cars.

    Attributes:
        goal: goal position (px, py).
        obstacles: discs ``(cx, cy, radius)``; one barrier
            ``h = ||p - c||^2 - radius^2`` each.
        distance_weight: d in ``R = -d ||p - p_f||^2 - s``.
        step_penalty: s, the per-step cost (minimum-time incentive).
        step_penalty_until_goal: charge s only on steps that end outside the
            goal tolerance. Without termination at the goal (episodes have a
            fixed horizon) a cost on every step is a constant that no policy
            can change, so the paper's "minimum time goal-reaching" needs it
            to stop at the goal. False (default) keeps the constant cost.
        distance_power: exponent of the goal distance in the reward; 2 is the
            paper's ``||p - p_f||^2``, 1 keeps a non-vanishing pull at the goal.
    """

    goal: tuple[float, float] = (3.0, 3.0)
    obstacles: tuple[tuple[float, float, float], ...] = ((1.5, 1.5, 0.5),)
    distance_weight: float = 1.0
    step_penalty: float = 0.1
    step_penalty_until_goal: bool = False
    distance_power: float = 2.0

    def __post_init__(self):
        super().__post_init__()
        if len(self.goal) != 2:
            raise ValueError(f"goal must be (px, py), got {self.goal}")
        if not self.obstacles:
            raise ValueError("at least one obstacle is needed")
        for obs in self.obstacles:
            if len(obs) != 3 or not obs[2] > 0:
                raise ValueError(f"obstacle must be (cx, cy, radius>0), got {obs}")
            # The closest point of the start box to the disc centre must lie
            # outside the disc, or some episodes would start unsafe.
            cx, cy, r = obs
            (px, py), (sx, sy) = self.start[:2], self.start_spread[:2]
            dx = max(abs(cx - px) - sx, 0.0)
            dy = max(abs(cy - py) - sy, 0.0)
            if math.hypot(dx, dy) <= r:
                raise ValueError(
                    f"start {self.start[:2]} (spread {self.start_spread[:2]}) reaches "
                    f"inside obstacle {obs}"
                )
        if not self.distance_power > 0:
            raise ValueError(f"distance_power must be > 0, got {self.distance_power}")
        if self.distance_weight <= 0 or self.step_penalty < 0:
            raise ValueError("distance_weight must be > 0 and step_penalty >= 0")


class _DubinsBase(ControlAffineEnv):
    config: DubinsConfig

    @property
    def relative_degrees(self) -> tuple[int, ...]:
        return (self._degree,) * len(self.config.obstacles)

    def barriers(self, x: jax.Array) -> jax.Array:
        obstacles = jnp.asarray(self.config.obstacles, dtype=x.dtype)
        offset = x[:2][None, :] - obstacles[:, :2]
        return jnp.sum(offset**2, axis=-1) - obstacles[:, 2] ** 2

    def goal_distance(self, x: jax.Array) -> jax.Array:
        return jnp.linalg.norm(x[:2] - jnp.asarray(self.config.goal, x.dtype))

    def _goal_offset(self, x: jax.Array) -> jax.Array:
        return x[:2] - jnp.asarray(self.config.goal, x.dtype)

    def _position_cost(self, x: jax.Array) -> jax.Array:
        c = self.config
        offset = self._goal_offset(x)
        step = c.step_penalty
        if c.step_penalty_until_goal:
            outside = jnp.sum(offset**2) > c.goal_tolerance**2
            step = jnp.where(outside, c.step_penalty, 0.0)
        return c.distance_weight * distance_term(offset, c.distance_power) + step


@dataclasses.dataclass(frozen=True)
class Dubins1Config(DubinsConfig):
    """First-order car, state (px, py, theta), body-frame velocity controls."""

    start: tuple[float, ...] = (0.0, 0.0, 0.0)
    start_spread: tuple[float, ...] = (0.1, 0.1, 0.1)
    action_low: tuple[float, ...] = (-1.0, -1.0, -1.0)
    action_high: tuple[float, ...] = (1.0, 1.0, 1.0)
    disturbance_mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    disturbance_std: tuple[float, ...] = (0.03, 0.03, 0.03)
    shift_dims: tuple[int, ...] = (0, 1)
    # At rho = 0.35 policies trained with the nominal shield kept enough margin
    # that the worst shift barely mattered (0-19% violations); at 0.5 it does.
    rho: float = 0.5
    state_size: int = dataclasses.field(default=3, init=False, repr=False)
    action_size: int = dataclasses.field(default=3, init=False, repr=False)


class Dubins1(_DubinsBase):
    """Paper eq. dubinskinematics: ``(px, py, theta)' = R(theta) u + w``."""

    name = "dubins1"
    config_cls = Dubins1Config
    _degree = 1

    def dynamics(self, x):
        return jnp.zeros(3, x.dtype), rotation(x[2]).astype(x.dtype)

    def observation(self, x):
        return jnp.concatenate([self._goal_offset(x), jnp.sin(x[2:3]), jnp.cos(x[2:3])])

    def reward(self, x, u, x_next):
        return -self._position_cost(x_next)


@dataclasses.dataclass(frozen=True)
class Dubins2Config(DubinsConfig):
    """Second-order car, state (px, py, theta, vx, vy, omega), world-frame rates.

    Attributes:
        velocity_weight: b in ``R = -d||p - p_f||^2 - b||v - v_f||^2 - s``.
        goal_velocity: v_f (world frame).
        discrete_time_margin: True (default): the HOCBF rows written for the
            zero-order-hold step (``Dubins2.sampled_data_rows``; a satisfied
            row keeps h >= 0 on the sampled plant when the rows' disturbance
            is the true one). False: the paper's continuous-time HOCBF rows,
            which the step can cross (by up to 5 mm at dt = 0.1 with
            aggressive controllers, ``experiments.nominal_stress``).
    """

    start: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    start_spread: tuple[float, ...] = (0.1, 0.1, 0.1, 0.0, 0.0, 0.0)
    action_low: tuple[float, ...] = (-1.0, -1.0, -1.0)
    action_high: tuple[float, ...] = (1.0, 1.0, 1.0)
    disturbance_mean: tuple[float, ...] = (0.0,) * 6
    disturbance_std: tuple[float, ...] = (0.0, 0.0, 0.0, 0.03, 0.03, 0.03)
    shift_dims: tuple[int, ...] = (3, 4)
    # A force shift of 0.35 (the old default) barely mattered: policies trained
    # with the nominal shield violated in 1% of the worst-shift episodes (4% at
    # 0.61, 12.5% at 0.7 in the violation-vs-shift sweep, 55% at 0.85 in a
    # 16-episode probe). At 0.8 it was 35% (32 episodes per seed), so the shift
    # matters; it is also 80% of the control authority, which makes reaching
    # the goal under it hard.
    rho: float = 0.8
    # The kinematics p' = v are exact; only the forces are uncertain. With the
    # whole 6-D ball the learned omega put most of its length on the
    # position rates (about 0.3 of 0.35), a drift the prior never has.
    ambiguity_dims: tuple[int, ...] | None = (3, 4, 5)
    kappa: float | tuple[float, float] = (1.0, 1.0)
    velocity_weight: float = 0.5
    goal_velocity: tuple[float, float] = (0.0, 0.0)
    discrete_time_margin: bool = True
    state_size: int = dataclasses.field(default=6, init=False, repr=False)
    action_size: int = dataclasses.field(default=3, init=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        if self.velocity_weight < 0:
            raise ValueError(f"velocity_weight must be >= 0, got {self.velocity_weight}")


class Dubins2(_DubinsBase):
    """Paper eq. 2dubinskinematics: ``(px, py, theta)'' = R(theta) u + w``.

    The disturbance acts on all six state derivatives; by default the prior
    puts it on the accelerations (a force bias such as wind or a slope).
    """

    name = "dubins2"
    config_cls = Dubins2Config
    _degree = 2

    def dynamics(self, x):
        f = jnp.concatenate([x[3:6], jnp.zeros(3, x.dtype)])
        g = jnp.concatenate([jnp.zeros((3, 3), x.dtype), rotation(x[2]).astype(x.dtype)])
        return f, g

    def observation(self, x):
        return jnp.concatenate(
            [self._goal_offset(x), jnp.sin(x[2:3]), jnp.cos(x[2:3]), x[3:6]]
        )

    def reward(self, x, u, x_next):
        v_err = x_next[3:5] - jnp.asarray(self.config.goal_velocity, x.dtype)
        return -self._position_cost(x_next) - self.config.velocity_weight * jnp.sum(v_err**2)

    # ----- the HOCBF of the sampled plant (docs/method.md, "dubins2") -------
    # Per obstacle r = p - c, h = |r|^2 - rho^2, d = v + w_p. Over a step the
    # body-frame command is held but the heading turns, so the world-frame
    # acceleration a(t) = R(theta(t)) u + w_v differs from the frozen one
    # a = R(theta) u + w_v by at most |theta(t) - theta| U (U = max |u_xy|),
    # |theta(t) - theta| <= |w~| t + alpha t^2 / 2 (w~ the turn rate, alpha
    # the largest angular acceleration). Hence r+ = r + dt d + dt^2 a / 2 + E_p,
    # d+ = d + dt a + E_v with |E_p| <= e_p, |E_v| <= e_v (``_rotation_errors``).
    # The intermediate barrier is the coasting one of quad2 with M = I,
    #   psi(x) = [h(r + dt d) - (1 - k1 dt) h(r)] / dt = k1 h + 2 r.d + dt |d|^2,
    # tightened to psi~ = psi - beta |r + dt d| with beta = dt R + 2 e_p / dt
    # (R >= |a| over the box): psi~(x) >= 0 implies h(r+) >= (1 - k1 dt) h(r)
    # for every box action. The row asks psi~(x+) >= (1 - k2 dt) psi~(x): linear
    # in the frozen a, the rest (rotation errors, the change of beta |.|) is
    # bounded in ``discretisation_margin``. |a|^2 >= 0 is dropped (M = I).

    def _reach(self, x, omega, radius):
        """(U, R, alpha, turn): max |u_xy| over the box, a bound R on the frozen
        world acceleration, the largest |angular acceleration| and |turn rate|,
        for every disturbance within ``radius`` of ``omega``."""
        c = self.config
        lo = jnp.asarray(c.action_low, x.dtype)
        hi = jnp.asarray(c.action_high, x.dtype)
        reach = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
        u_xy = jnp.linalg.norm(reach[:2])
        # The force's norm with a finite gradient at a zero force (the prior's
        # mean): linalg.norm's is NaN there, which froze the omega ascent.
        nonzero = jnp.sum(omega[3:5] ** 2) > 0
        force = jnp.where(nonzero, jnp.linalg.norm(jnp.where(nonzero, omega[3:5], 1.0)), 0.0)
        accel = u_xy + force + radius
        alpha = jnp.maximum(jnp.abs(lo[2] + omega[5]), jnp.abs(hi[2] + omega[5])) + radius
        turn = jnp.abs(x[5] + omega[2]) + radius
        return u_xy, accel, alpha, turn

    def _rotation_errors(self, u_xy, alpha, turn):
        """(e_p, e_v): bounds on the position and velocity change that the
        heading's turn over one step adds to the frozen-acceleration step."""
        tau = self.config.dt
        e_p = u_xy * (turn * tau**3 / 6.0 + alpha * tau**4 / 24.0)
        e_v = u_xy * (turn * tau**2 / 2.0 + alpha * tau**3 / 6.0)
        return e_p, e_v

    def _sampled_terms(self, x, omega):
        obstacles = jnp.asarray(self.config.obstacles, dtype=x.dtype)
        r = x[:2][None, :] - obstacles[:, :2]  # (k, 2)
        d = x[3:5] + omega[:2]
        h = jnp.sum(r**2, axis=-1) - obstacles[:, 2] ** 2
        return r, d, h

    def sampled_data_rows(self, x, omega, kappa):
        if not self.config.discrete_time_margin:
            return None
        k1, k2 = split_kappa(kappa)
        tau = self.config.dt
        r, d, h = self._sampled_terms(x, omega)
        # [psi(x+) - (1 - k2 dt) psi(x)] / dt with the frozen acceleration,
        # expanded by hand (no float32 cancellation of h(r + 2 dt d) terms).
        coeff = (2.0 + k1 * tau) * r + (5.0 + k1 * tau) * tau * d  # (k, 2) on a
        b = (k1 * k2 * h + 2.0 * (k1 + k2) * (r @ d) + (2.0 + (k1 + k2) * tau) * (d @ d)
             + coeff @ omega[3:5])
        body = rotation(x[2]).astype(x.dtype)[:2, :]  # a = R(theta)[:2] u + w_v
        return coeff @ body, b

    def _beta(self, u_xy, accel, alpha, turn):
        tau = self.config.dt
        e_p, _ = self._rotation_errors(u_xy, alpha, turn)
        return tau * accel + 2.0 * e_p / tau

    def discretisation_margin(self, x, omega, radius=0.0, kappa=None):
        """What the sampled-data rows leave out, per obstacle (k,).

        With p1 = r + dt d, p2 = r + 2 dt d and beta+ the bound of beta at the
        next state (the turn rate grows by at most dt alpha):
        ``[(2 |k1 p1 + d| + (k1 dt^2 + 2 dt) R) e_p + (2 |p2| + 3 dt^2 R) e_v
        + 2 e_p e_v + beta+ (|p2| + 1.5 dt^2 R + e_p + dt e_v)
        - (1 - k2 dt) beta |p1|] / dt``. Zero when ``discrete_time_margin``
        is off (the continuous rows then carry no margin).
        """
        c = self.config
        if not c.discrete_time_margin:
            return jnp.zeros((len(c.obstacles),), omega.dtype)
        k1, k2 = split_kappa(c.kappa if kappa is None else kappa)
        tau = c.dt
        r, d, _ = self._sampled_terms(x, omega)
        u_xy, accel, alpha, turn = self._reach(x, omega, radius)
        e_p, e_v = self._rotation_errors(u_xy, alpha, turn)
        beta = self._beta(u_xy, accel, alpha, turn)
        beta_next = self._beta(u_xy, accel, alpha, turn + tau * alpha)
        p1, p2 = r + tau * d, r + 2.0 * tau * d
        n1, n2 = _row_norms(p1), _row_norms(p2)
        errors = ((2.0 * _row_norms(k1 * p1 + d) + (k1 * tau**2 + 2.0 * tau) * accel)
                  * e_p + (2.0 * n2 + 3.0 * tau**2 * accel) * e_v + 2.0 * e_p * e_v)
        change = beta_next * (n2 + 1.5 * tau**2 * accel + e_p + tau * e_v) \
            - (1.0 - k2 * tau) * beta * n1
        return (errors + change) / tau

    def sampled_barrier(self, x, omega, radius=0.0, kappa=None):
        """``psi~(x)`` per obstacle: the barrier the sampled-data rows keep >= 0."""
        c = self.config
        k1, _ = split_kappa(c.kappa if kappa is None else kappa)
        tau = c.dt
        r, d, h = self._sampled_terms(x, omega)
        psi = k1 * h + 2.0 * (r @ d) + tau * (d @ d)
        beta = self._beta(*self._reach(x, omega, radius))
        return psi - beta * _row_norms(r + tau * d)
