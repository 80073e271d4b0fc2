"""Safety environments: pure-JAX control-affine dynamics with brax interop."""

from dsrl_jax.envs.base import ControlAffineEnv, EnvConfig, rk4_step
from dsrl_jax.envs.dubins import Dubins1, Dubins1Config, Dubins2, Dubins2Config, rotation
from dsrl_jax.envs.probe import Probe, ProbeConfig
from dsrl_jax.envs.quad import (
    Quad,
    Quad2,
    Quad2Config,
    QuadConfig,
    QuadGain,
    QuadGainConfig,
    attitude_to_thrust,
    glide_slope_matrix,
    thrust_to_attitude,
)
from dsrl_jax.envs.registry import ENVIRONMENTS, make, names

__all__ = [
    "ControlAffineEnv", "EnvConfig", "rk4_step", "Dubins1", "Dubins1Config", "Dubins2",
    "Dubins2Config", "rotation", "Quad", "Quad2", "QuadConfig", "Quad2Config", "QuadGain",
    "QuadGainConfig", "attitude_to_thrust", "glide_slope_matrix", "thrust_to_attitude",
    "ENVIRONMENTS", "make", "names", "Probe", "ProbeConfig",
]
