"""A probe system whose worst case and shielded optimum are known in closed form.

``x' = u + w`` on a line, ``u in [-1, 1]``, a wall ``h = wall - x >= 0`` and a
goal beyond the wall, so the best policy pushes into the wall and only the
shield stops it. With the row ``-(u + w_hat) + kappa h >= 0`` and a constant
true w, the exact step ``x+ = x + dt (u + w)`` gives
``h+ >= (1 - kappa dt) h + dt (w_hat - w)``: no violation whenever
``w_hat >= w`` and ``kappa dt <= 1``, and the shielded policy comes to rest at
``h = (w_hat - w) / kappa``. The loss of paper eq. loss grows with ``w_hat``
(a larger assumed push keeps the car further from the goal), so its maximum
over the ball ``|w_hat - c| <= rho`` is ``c + rho``. Tests train on it end to
end in seconds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dsrl_jax.envs.base import ControlAffineEnv, EnvConfig


@dataclasses.dataclass(frozen=True)
class ProbeConfig(EnvConfig):
    """Attributes:
        wall: position of the barrier (safe: x <= wall).
        goal: target position, beyond the wall.
    """

    dt: float = 0.1
    horizon: int = 40
    start: tuple[float, ...] = (0.0,)
    start_spread: tuple[float, ...] = (0.2,)
    goal_tolerance: float = 0.05
    action_low: tuple[float, ...] = (-1.0,)
    action_high: tuple[float, ...] = (1.0,)
    disturbance_mean: tuple[float, ...] = (0.0,)
    disturbance_std: tuple[float, ...] = (0.0,)
    rho: float = 0.3
    shift_dims: tuple[int, ...] = (0,)
    kappa: float | tuple[float, float] = 1.0
    wall: float = 1.0
    goal: float = 1.5
    state_size: int = dataclasses.field(default=1, init=False, repr=False)
    action_size: int = dataclasses.field(default=1, init=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        if not self.goal > self.wall:
            raise ValueError(f"goal must lie beyond the wall, got goal {self.goal} "
                             f"and wall {self.wall}")
        if self.start[0] + self.start_spread[0] >= self.wall:
            raise ValueError(f"start {self.start} (spread {self.start_spread}) reaches the "
                             f"wall at {self.wall}")


class Probe(ControlAffineEnv):
    """``x' = u + w`` with one wall (relative degree 1)."""

    name = "probe"
    config_cls = ProbeConfig

    def dynamics(self, x):
        return jnp.zeros(1, x.dtype), jnp.ones((1, 1), x.dtype)

    def barriers(self, x):
        return jnp.asarray(self.config.wall, x.dtype) - x

    @property
    def relative_degrees(self) -> tuple[int, ...]:
        return (1,)

    def observation(self, x):
        return x - jnp.asarray(self.config.goal, x.dtype)

    def reward(self, x, u, x_next):
        return -jnp.abs(x_next[0] - self.config.goal)

    def goal_distance(self, x: jax.Array) -> jax.Array:
        # Success means reaching the shielded optimum next to the wall.
        return jnp.abs(x[0] - self.config.wall)
