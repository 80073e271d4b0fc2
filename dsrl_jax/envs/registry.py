"""Environment registry: ``make(name, **overrides)`` and brax registration."""

from __future__ import annotations

import dataclasses

from brax import envs as brax_envs

from dsrl_jax.envs.base import ControlAffineEnv
from dsrl_jax.envs.dubins import Dubins1, Dubins1Discs, Dubins2
from dsrl_jax.envs.probe import Probe
from dsrl_jax.envs.quad import Quad, Quad2, QuadGain

ENVIRONMENTS: dict[str, type[ControlAffineEnv]] = {
    cls.name: cls for cls in (Dubins1, Dubins2, Quad, Quad2, Dubins1Discs, QuadGain, Probe)
}
BRAX_PREFIX = "dsrl_"


def names() -> tuple[str, ...]:
    """Valid environment names."""
    return tuple(ENVIRONMENTS)


def make(name: str, **overrides) -> ControlAffineEnv:
    """Build an environment with its default config, fields overridden by keyword.

    Raises:
        ValueError: for an unknown name (listing the valid ones), an unknown
            config field, or an invalid config value.
    """
    if name not in ENVIRONMENTS:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(names())}")
    cls = ENVIRONMENTS[name]
    fields = {f.name for f in dataclasses.fields(cls.config_cls) if f.init}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown config field(s) {unknown} for env {name!r}; valid: {sorted(fields)}"
        )
    return cls(cls.config_cls(**overrides))


def _register_with_brax() -> None:
    for env_name in ENVIRONMENTS:
        brax_envs.register_environment(
            BRAX_PREFIX + env_name, lambda _n=env_name, **kw: make(_n, **kw)
        )


_register_with_brax()
