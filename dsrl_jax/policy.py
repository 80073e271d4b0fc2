"""Trained policies loaded back from run folders, for plain Python use."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from dsrl_jax import ddpg
from dsrl_jax import shield as shield_lib
from dsrl_jax.configs import Config


class LoadedPolicy:
    """The shielded deterministic policy of every seed of a run.

    Attributes:
        env: the environment the run trained on.
        config: the run's config.
        shield: the shield mode name.
        shield_params: the shield's ``ShieldParams``.
        omega: (seeds, n) the shield's disturbance: learned (dsrl) or nominal.
        learners: the seeds' DDPG states (leading seed axis).
    """

    def __init__(self, config: Config, learners, omega):
        self.config = config
        self.env = config.make_env()
        self.shield = config.shield
        self.shield_params = shield_lib.ShieldParams(
            mode=config.shield, kappa=config.class_k, radius=config.ball_radius)
        self.learners = learners
        self.omega = omega

    @property
    def num_seeds(self) -> int:
        return int(self.omega.shape[0])

    def learner(self, seed: int = 0):
        return jax.tree.map(lambda leaf: leaf[seed], self.learners)

    def raw_action(self, obs: jax.Array, seed: int = 0) -> jax.Array:
        """mu(obs) of one seed, before the shield."""
        return ddpg.act(self.learner(seed), self.config.ddpg, obs)

    def act_x(self, x: jax.Array, seed: int = 0, omega_hat=None) -> jax.Array:
        """The shielded deterministic action at physical state x."""
        omega = self.omega[seed] if omega_hat is None else omega_hat
        u = self.raw_action(self.env.observation(x), seed)
        return shield_lib.rectify(u, x, omega, self.env, self.shield_params)[0]

    def act(self, state, seed: int = 0) -> jax.Array:
        """The shielded deterministic action u_r for one brax ``State``."""
        return self.act_x(state.pipeline_state, seed)


def load_policy(run_dir) -> LoadedPolicy:
    """Load a run folder written by ``dsrl_jax.runner.run`` (or the CLI)."""
    from dsrl_jax import runner, train

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise runner.RunError(f"{run_dir} is not a run folder (no config.json)")
    config = Config.from_dict(json.loads((run_dir / "config.json").read_text()))
    seeds = json.loads((run_dir / "run.json").read_text())["seeds"]
    fns = train.make_train_fns(config)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    template = jax.eval_shape(jax.vmap(fns.init), keys)
    template = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)
    state, _ = runner.load_checkpoint(run_dir, template)
    return LoadedPolicy(config, state.learner, jnp.asarray(state.omega))
