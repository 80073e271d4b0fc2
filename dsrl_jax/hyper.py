"""The hyperparameters a compiled run reads as data rather than as constants.

``Hyper`` holds the values a study varies first: the ball's radius ρ, the
CBF gains κ, the two learning rates and the ω ascent's step. They are traced
leaves of the training state (``train.TrainState.hyper``), so one compiled
program trains any values of them, and ``jax.vmap`` over a stacked ``Hyper``
trains a grid × seeds at once (``experiment.grid``). Everything else in a
``Config`` (network sizes, horizons, the shield mode) fixes array shapes or
program structure and stays static.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
from flax import struct

from dsrl_jax.shield import ShieldParams

# A swept name -> the config field (``Config.override`` key) that holds it.
FIELDS = {
    "rho": "env.rho",
    "kappa": "env.kappa",
    "actor_lr": "ddpg.actor_lr",
    "critic_lr": "ddpg.critic_lr",
    "omega_lr": "omega_lr",
}


@struct.dataclass
class Hyper:
    """One run's traced hyperparameters (every leaf a float array).

    Attributes:
        rho: the ambiguity ball's radius (the ascent's ball, robust rows).
        kappa: the rows' class-K gain(s), shape () or (2,) as the env's.
        actor_lr, critic_lr: Adam's learning rates (before any decay).
        omega_lr: the ascent step alpha of paper eq. GAupdate.
    """

    rho: jax.Array
    kappa: jax.Array
    actor_lr: jax.Array
    critic_lr: jax.Array
    omega_lr: jax.Array

    def shield_params(self, mode: str) -> ShieldParams:
        """The shield of mode ``mode`` with these gains and radius."""
        return ShieldParams(mode=mode, kappa=self.kappa, rho=self.rho)


def _floats(value) -> jax.Array:
    # The default float dtype: float32, or float64 under jax_enable_x64.
    return jnp.asarray(value, dtype=jnp.result_type(float))


def from_config(config) -> Hyper:
    """The ``Hyper`` a ``Config`` holds."""
    return Hyper(rho=_floats(config.rho), kappa=_floats(config.kappa),
                 actor_lr=_floats(config.ddpg.actor_lr), critic_lr=_floats(config.ddpg.critic_lr),
                 omega_lr=_floats(config.omega_lr))


def structure_key(config) -> str:
    """What fixes a config's compiled programs: everything but ``FIELDS``'
    values (kappa's length stays, it is an array shape). Two configs with one
    key compile to one program, the ``Hyper`` values passed as data."""
    data = config.to_dict()
    for field in FIELDS.values():
        section, _, name = field.rpartition(".")
        holder = data[{"env": "env_config"}.get(section, section)] if section else data
        value = holder.pop(name)
        if name == "kappa" and isinstance(value, tuple):
            holder["kappa_length"] = len(value)
    return json.dumps(data, sort_keys=True, default=str)


def stack(configs) -> Hyper:
    """One ``Hyper`` with a leading axis over ``configs`` (which must agree on
    every field outside ``FIELDS`` and on the shape of kappa)."""
    hypers = [from_config(c) for c in configs]
    shapes = {h.kappa.shape for h in hypers}
    if len(shapes) > 1:
        raise ValueError(f"kappa must have one shape across the runs, got {sorted(shapes)}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hypers)
