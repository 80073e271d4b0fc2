"""First- and second-order Dubins cars among disc obstacles (paper eqs.
dubinskinematics and 2dubinskinematics)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from dsrl_jax.envs.base import ControlAffineEnv, EnvConfig, distance_term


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


# dubins1's disc on the straight line to the goal with a smaller disc on either
# side of it: every detour passes between two barriers, so the shield is a
# three-row QP (the multi-row case of `dsrl_jax.qp`).
THREE_DISCS = ((1.5, 1.5, 0.5), (0.6, 2.4, 0.35), (2.4, 0.6, 0.35))


@dataclasses.dataclass(frozen=True)
class Dubins1DiscsConfig(Dubins1Config):
    """`Dubins1Config` among the three discs of `THREE_DISCS`."""

    obstacles: tuple[tuple[float, float, float], ...] = THREE_DISCS


class Dubins1Discs(Dubins1):
    """The first-order car among three discs: three barriers, one row each."""

    name = "dubins1_discs"
    config_cls = Dubins1DiscsConfig


@dataclasses.dataclass(frozen=True)
class Dubins2Config(DubinsConfig):
    """Second-order car, state (px, py, theta, vx, vy, omega), world-frame rates.

    Attributes:
        velocity_weight: b in ``R = -d||p - p_f||^2 - b||v - v_f||^2 - s``.
        goal_velocity: v_f (world frame).
        discrete_time_margin: True (default): the HOCBF rows written for the
            zero-order-hold step (``dsrl_jax.rows.sampled``; a satisfied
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
    # rho 0.8 on the forces: at 0.35 the worst force shift barely matters to
    # policies trained with the nominal shield; at 0.8 (80% of the control
    # authority) it does (docs/method.md, "Tuned training defaults").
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
