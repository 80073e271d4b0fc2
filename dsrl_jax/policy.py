"""Policies you can hold: ``(config, actor params, omega) -> policy``.

``make_actor`` is the raw deterministic actor mu(obs); ``make_policy`` is the
shielded policy ``x -> u_r`` that runs it through the config's shield with the
disturbance ``omega``. Training, evaluation, the worst-case search and
``load_policy`` all act through these. A run folder saves the policy
(``policy.msgpack``: every seed's actor parameters and omega) apart from the
resume checkpoint, so acting needs no replay buffer.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from dsrl_jax import shield as shield_lib
from dsrl_jax.configs import Config
from dsrl_jax.learner import ddpg, networks

POLICY_FILE = "policy.msgpack"


class PolicyFileError(ValueError):
    """A run folder's policy cannot be read (missing, corrupt, or not its config's)."""


def action_bounds(config: Config) -> tuple[np.ndarray, np.ndarray]:
    """The action box as concrete float32 arrays (the env's own ``action_low``
    is a jnp array, which is a tracer when built inside a traced function)."""
    c = config.env_config
    return np.asarray(c.action_low, np.float32), np.asarray(c.action_high, np.float32)


def make_actor(config: Config, actor_params):
    """``actor(obs) -> mu(obs)`` of one seed's actor parameters (jittable)."""
    low, high = action_bounds(config)

    def actor(obs):
        return ddpg.act(actor_params, config.ddpg, obs, low, high)

    return actor


def make_policy(config: Config, actor_params, omega, actor=None):
    """``policy(x) -> u_r``: the shielded deterministic action at physical state x
    (of ``actor``, default ``make_actor(config, actor_params)``)."""
    env = config.make_env()
    actor = make_actor(config, actor_params) if actor is None else actor
    params = config.shield_params

    def policy(x):
        return shield_lib.rectify(actor(env.observation(x)), x, omega, env, params)[0]

    return policy


def init_actor_params(config: Config, key: jax.Array):
    """Fresh actor parameters of ``config`` (the template a saved policy fills)."""
    env = config.make_env()
    low, high = action_bounds(config)
    actor, _ = networks.make_networks(config.ddpg, tuple(low.tolist()), tuple(high.tolist()))
    return actor.init(key, jnp.zeros((env.observation_size,), jnp.float32))


def save_policy(run_dir, actor_params, omega) -> None:
    """Write every seed's actor parameters (leading seed axis) and omega."""
    path = Path(run_dir) / POLICY_FILE
    tmp = path.with_suffix(".msgpack.tmp")
    blob = {"actor_params": jax.device_get(actor_params), "omega": jax.device_get(omega)}
    tmp.write_bytes(serialization.to_bytes(blob))
    tmp.replace(path)


class LoadedPolicy:
    """The shielded deterministic policy of every seed of a run.

    Attributes:
        config: the run's config; ``env``: its environment.
        shield: the shield mode name; ``shield_params``: its ``ShieldParams``.
        omega: (seeds, n) the shield's disturbance: learned (dsrl) or nominal.
        actor_params: every seed's actor parameters (leading seed axis).

    ``actor_factory(seed_params) -> actor(obs)`` builds one seed's raw actor
    (default: this project's DDPG actor, ``make_actor``); another agent's
    policy (e.g. ``brax_agents.policy_from_brax``) plugs in here and is then
    shielded and evaluated like the project's own.
    """

    def __init__(self, config: Config, actor_params, omega, actor_factory=None):
        self.config = config
        self.env = config.make_env()
        self.shield = config.shield
        self.shield_params = config.shield_params
        self.actor_params = actor_params
        self.omega = jnp.asarray(omega)
        self._actor_factory = actor_factory

    def make_actor(self, seed_params):
        """The raw actor ``mu(obs)`` of one seed's parameters (jittable in them)."""
        if self._actor_factory is None:
            return make_actor(self.config, seed_params)
        return self._actor_factory(seed_params)

    @property
    def num_seeds(self) -> int:
        return int(self.omega.shape[0])

    def seed_params(self, seed: int = 0):
        """One seed's actor parameters."""
        if isinstance(seed, bool) or not isinstance(seed, int) or not \
                0 <= seed < self.num_seeds:
            raise ValueError(f"seed must be an int in [0, {self.num_seeds}), got {seed!r}")
        return jax.tree.map(lambda leaf: leaf[seed], self.actor_params)

    def actor(self, seed: int = 0):
        """mu(obs) of one seed, before the shield."""
        return self.make_actor(self.seed_params(seed))

    def policy(self, seed: int = 0, omega_hat=None):
        """The shielded policy ``x -> u_r`` of one seed (its own omega by default)."""
        omega = self.omega[self.seed_index(seed)] if omega_hat is None else omega_hat
        return make_policy(self.config, self.seed_params(seed), omega, self.actor(seed))

    def with_shield(self, mode: str, omega=None, **overrides) -> LoadedPolicy:
        """The same actors behind another shield: ``mode`` with ``omega`` per
        seed (seeds, n), by default the run's own omega when ``mode`` is the
        run's shield and the prior's mean otherwise (what the nominal and
        robust shields are built around). ``overrides`` (dotted config
        fields, e.g. ``**{"env.robust_inner": "linearised"}``) change how that
        shield builds its rows."""
        config = self.config.override(shield=mode, **overrides)
        if omega is None:
            centre = config.make_env().disturbance_mean
            omega = self.omega if mode == self.shield else jnp.tile(centre[None],
                                                                   (self.num_seeds, 1))
        omega = jnp.asarray(omega)
        if omega.shape != self.omega.shape:
            raise ValueError(f"omega must have shape {self.omega.shape} (seeds, n), "
                             f"got {omega.shape}")
        return LoadedPolicy(config, self.actor_params, omega, self._actor_factory)

    def seed_index(self, seed: int) -> int:
        self.seed_params(seed)  # validates
        return seed

    def raw_action(self, obs: jax.Array, seed: int = 0) -> jax.Array:
        return self.actor(seed)(obs)

    def act_x(self, x: jax.Array, seed: int = 0, omega_hat=None) -> jax.Array:
        """The shielded deterministic action at physical state x."""
        return self.policy(seed, omega_hat)(x)

    def act(self, state, seed: int = 0) -> jax.Array:
        """The shielded deterministic action u_r for one brax ``State``."""
        return self.act_x(state.pipeline_state, seed)


def load_policy(run_dir) -> LoadedPolicy:
    """The policy a run folder saved (``config.json`` and ``policy.msgpack``)."""
    run_dir = Path(run_dir)
    config_path, path = run_dir / "config.json", run_dir / POLICY_FILE
    if not config_path.is_file():
        raise PolicyFileError(f"{run_dir} is not a run folder (no config.json)")
    try:
        config = Config.from_dict(json.loads(config_path.read_text()))
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise PolicyFileError(f"{config_path}: not a valid config ({exc})") from None
    if not path.is_file():
        raise PolicyFileError(f"{run_dir} has no saved policy ({POLICY_FILE} is missing)")
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        omega = jnp.asarray(raw["omega"])
        seeds = int(omega.shape[0])
        template = jax.eval_shape(jax.vmap(lambda k: init_actor_params(config, k)),
                                  jax.random.split(jax.random.PRNGKey(0), seeds))
        params = serialization.from_state_dict(template, raw["actor_params"])
    except Exception as exc:  # msgpack, key and structure errors all mean "corrupt"
        raise PolicyFileError(f"{path}: unreadable or corrupt ({type(exc).__name__})") from None
    want = jax.tree.map(lambda s: s.shape, template)
    got = jax.tree.map(lambda a: jnp.shape(a), params)
    if want != got or omega.shape != (seeds, config.make_env().state_size):
        raise PolicyFileError(f"{path}: its shapes do not match {config_path} "
                              "(saved by another config?)")
    params = jax.tree.map(jnp.asarray, params)
    return LoadedPolicy(config, params, omega)
