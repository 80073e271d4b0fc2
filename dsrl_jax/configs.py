"""Frozen training configs with a tuned default per environment.

``get(name)`` returns the default ``Config`` of an env; change it with
``dataclasses.replace`` (or ``Config.override`` with dotted keys, as the CLI
does). Everything is validated on construction with errors that name the
field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

from dsrl_jax import envs
from dsrl_jax.ddpg import DDPGConfig
from dsrl_jax.envs.base import EnvConfig
from dsrl_jax.shield import MODES


@dataclasses.dataclass(frozen=True)
class Config:
    """One training run (all seeds share it).

    Attributes:
        env: environment name (``dsrl_jax.envs.names()``).
        env_config: the environment's config (None: its defaults).
        shield: shield mode, one of ``dsrl_jax.shield.MODES``.
        kappa: class-K gain(s) of the CBF rows (None: the env's default).
        episodes: training episodes.
        chunk_episodes: episodes per compiled chunk; the host logs, shows
            progress and checkpoints between chunks.
        warmup_steps: env steps with uniformly random actions and no updates.
        buffer_capacity: replay capacity (static).
        ddpg: learner hyperparameters.
        omega_lr: ascent step alpha of paper eq. GAupdate (units of w when
            ``omega_normalize``); must be > 0.
        omega_steps: ascent steps at the end of each episode (dsrl only).
        omega_samples: prior samples w0 (from the buffer) per ascent step.
        omega_normalize: normalised-gradient ascent (see ``dro.ascent_step``).
        rho_d: single-level ball radius (None: the env's rho).
        eval_episodes: deterministic evaluation rollouts per training episode
            (their success and violations are the run's reported figures).
    """

    env: str = "dubins1"
    env_config: EnvConfig | None = None
    shield: str = "nominal"
    kappa: float | tuple[float, float] | None = None
    episodes: int = 100
    chunk_episodes: int = 10
    warmup_steps: int = 1000
    buffer_capacity: int = 50_000
    ddpg: DDPGConfig = DDPGConfig()
    omega_lr: float = 0.05
    omega_steps: int = 1
    omega_samples: int = 4
    omega_normalize: bool = True
    rho_d: float | None = None
    eval_episodes: int = 1

    def __post_init__(self):
        if self.env not in envs.names():
            raise ValueError(f"unknown env {self.env!r}; valid: {', '.join(envs.names())}")
        if self.env_config is None:
            object.__setattr__(self, "env_config", envs.make(self.env).config)
        elif not isinstance(self.env_config, envs.ENVIRONMENTS[self.env].config_cls):
            raise ValueError(f"env_config must be a {self.env} config")
        if self.shield not in MODES:
            raise ValueError(f"unknown shield {self.shield!r}; valid: {', '.join(MODES)}")
        for name in ("episodes", "chunk_episodes", "buffer_capacity", "omega_samples",
                     "eval_episodes"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.warmup_steps < self.ddpg.batch_size:
            raise ValueError(f"warmup_steps ({self.warmup_steps}) must be >= ddpg.batch_size "
                             f"({self.ddpg.batch_size}) so the first update has a full batch")
        if not (math.isfinite(self.omega_lr) and self.omega_lr > 0):
            raise ValueError(f"omega_lr (ascent step) must be > 0, got {self.omega_lr}: the "
                             "ascent maximises the loss, a negative step would minimise it")
        if self.omega_steps < 0:
            raise ValueError(f"omega_steps must be >= 0, got {self.omega_steps}")
        if self.rho_d is not None and not self.rho_d > 0:
            raise ValueError(f"rho_d (ball radius) must be > 0, got {self.rho_d}")
        if self.kappa is not None:
            ks = self.kappa if isinstance(self.kappa, tuple) else (self.kappa,)
            if len(ks) not in (1, 2) or not all(k > 0 for k in ks):
                raise ValueError(f"kappa must be a positive scalar or pair, got {self.kappa}")

    # ----- derived values ----------------------------------------------------
    def make_env(self):
        return envs.ENVIRONMENTS[self.env](self.env_config)

    @property
    def class_k(self):
        return self.env_config.kappa if self.kappa is None else self.kappa

    @property
    def ball_radius(self) -> float:
        return self.env_config.rho if self.rho_d is None else self.rho_d

    # ----- (de)serialisation and overrides --------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        data = dict(data)
        env_cls = envs.ENVIRONMENTS[data["env"]].config_cls
        # A config saved before a field existed gets the value that reproduces
        # its run, not today's default (which may differ per env).
        env_values = {**LEGACY_ENV_FIELDS, **data["env_config"]}
        data["env_config"] = _build(env_cls, env_values)
        data["ddpg"] = _build(DDPGConfig, {**LEGACY_DDPG_FIELDS, **data["ddpg"]})
        return cls(**{k: _tupled(v) for k, v in data.items()})

    def override(self, **dotted: Any) -> Config:
        """Replace fields by dotted name: ``episodes``, ``ddpg.actor_lr``, ``env.dt``."""
        flat = self.to_dict()
        for key, value in dotted.items():
            section, _, field = key.partition(".")
            target = {"env": "env_config"}.get(section, section) if field else None
            if field:
                if target not in ("env_config", "ddpg") or field not in flat[target]:
                    raise ValueError(f"unknown config field {key!r}; valid: {field_names(self)}")
                flat[target][field] = value
            elif key in flat and key not in ("env_config", "ddpg"):
                flat[key] = value
            else:
                raise ValueError(f"unknown config field {key!r}; valid: {field_names(self)}")
        if flat["env"] != self.env:  # a different env brings its own defaults
            flat["env_config"] = dataclasses.asdict(get(flat["env"]).env_config)
        return Config.from_dict(flat)


# Env fields added after run folders were first written, with the value that
# the older runs effectively used: the whole ball, the continuous-time rows
# (dubins2 before its sampled-data rows), no lateral lookahead (quad2).
LEGACY_ENV_FIELDS: dict[str, Any] = {"ambiguity_dims": None, "discrete_time_margin": False,
                                     "lateral_lookahead": 0.0, "step_penalty_until_goal": False}
# DDPG options added later; these values run the code the older runs ran
# (the parameter tree and the updates are unchanged with them).
LEGACY_DDPG_FIELDS: dict[str, Any] = {"twin_critics": False, "target_noise_std": 0.0,
                                      "target_noise_clip": 0.5, "policy_delay": 1,
                                      "intervention_penalty": 0.0}


def _tupled(value):
    if isinstance(value, list):
        return tuple(_tupled(v) for v in value)
    return value


def _build(cls, values: dict[str, Any]):
    init = {f.name for f in dataclasses.fields(cls) if f.init}
    return cls(**{k: _tupled(v) for k, v in values.items() if k in init})


def field_names(config: Config) -> list[str]:
    """Every overridable field as a dotted name."""
    out = [f.name for f in dataclasses.fields(config) if f.name not in ("env_config", "ddpg")]
    out += [f"env.{f.name}" for f in dataclasses.fields(config.env_config) if f.init]
    out += [f"ddpg.{f.name}" for f in dataclasses.fields(config.ddpg)]
    return out


def field_type(config: Config, dotted: str):
    """The annotated type of a dotted field (for parsing CLI strings)."""
    section, _, field = dotted.partition(".")
    owner = {"env": type(config.env_config), "ddpg": DDPGConfig}.get(section) if field else Config
    hints = typing.get_type_hints(owner)
    return hints[field or section]


# Tuned per env (measured figures: tests/test_training_slow.py). Shared by all:
# distance_power 1 (the paper's squared distance makes the pull vanish near
# the goal, so policies stall short of the tolerance), noise 0.2, gradient
# clip 10, actor lr 3e-4, and a critic wider than the actor (critic precision
# near the goal is what decides whether the policy settles inside the
# tolerance: with a 64x64 critic dubins1 settled 0.25-0.4 m off the goal in
# about a third of the seeds).
_DEFAULTS: dict[str, dict[str, Any]] = {
    "dubins1": {
        "episodes": 150,
        "env": {"goal_tolerance": 0.3, "distance_power": 1.0},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 3e-4,
                 "critic_hidden": (256, 256)},
    },
    # Second order: dt 0.1 over 100 steps (the same 10 s, kappa*dt = 0.1) halves
    # the steps the value has to propagate over; gamma 0.98 and actor lr 1e-4
    # against the late collapse seen at 3e-4; a wider start box (the obstacle
    # still blocks the straight line from every start) for state coverage;
    # 300 episodes; TD3's twin critics, target smoothing and policy delay.
    # Failing seeds creep towards the goal and stop 0.3-0.45 m short (replays
    # of two runs' final policies). Measured
    # with the sampled-data rows (nominal shield, final-window success):
    # plain DDPG 0.13/0.57/0.93 (seeds 0-2); TD3 1.0/1.0/1.0 (0-2) and
    # 1.0/1.0/0.23 (3-5); twin critics only 1.0/0.83/1.0, 1.0/1.0/1.0, 1.0/1.0/0.4
    # (0-8); twin with 150 steps 0.4/1.0/1.0, 1.0/1.0/0.97. No violating
    # episode in any of these runs. Those figures came from an earlier host; on
    # an AVX2 host the same TD3 default gave 1.0/0.0/1.0 (seed 1 reached 1.0,
    # then settled 0.3 m off in its last 60 episodes). The paper's s is a
    # minimum-time cost, and with a fixed horizon a cost on every step is a
    # constant, so it is charged only outside the goal tolerance
    # (step_penalty_until_goal): s = 0.1 left seed 1's collapse (0.40 -> 0.0);
    # s = 0.5 gave 1.0/1.0/1.0 and s = 1.0 1.0/1.0/1.0 with deeper dips.
    "dubins2": {
        "episodes": 300,
        "env": {"goal_tolerance": 0.3, "distance_power": 1.0, "dt": 0.1, "horizon": 100,
                "start_spread": (0.3, 0.3, 0.3, 0.0, 0.0, 0.0),
                "step_penalty": 0.5, "step_penalty_until_goal": True},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 1e-4, "gamma": 0.98,
                 "critic_hidden": (256, 256), "twin_critics": True,
                 "target_noise_std": 0.2, "target_noise_clip": 0.5, "policy_delay": 2},
    },
    # The cone's apex 0.5 m below the landing site: with the apex at the goal
    # (the paper's drawing) the goal lies on the barrier's boundary, where
    # dh/dx = 0 and the discrete-time margin makes the row infeasible, so
    # the quad cannot get within the tolerance (success 1/0/0 measured).
    # kappa 2 (kappa*dt = 0.1): with kappa 1 the dsrl and robust rows (the
    # margin plus 2 |M r| rho) forbid the last 0.3 m of the descent, so they
    # never reached the goal (0/5 seeds); 200 episodes (5 seeds: nominal
    # 1.0 x 5, dsrl 1.0/1.0/0.6/1.0/1.0; at 120 episodes nominal failed 2/5).
    "quad": {
        "episodes": 200,
        "env": {"distance_power": 1.0, "cone_apex_depth": 0.5, "kappa": 2.0},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 3e-4,
                 "critic_hidden": (128, 128)},
    },
    # The sampled-data shield with its 0.5 s lateral lookahead (the env's
    # default) and the apex 0.5 m below the landing site (as for quad: at the
    # apex the rows lose their authority). Without the lookahead, intermediate
    # policies flew into states where no box action keeps the row (QP
    # infeasible, h < 0 in up to 16 of 400 training episodes per seed; runs not
    # committed) and seeds diverged; with it no training episode of 3 seeds had
    # an infeasible QP. gamma 0.98, actor lr 1e-4 and a 256x256 critic as for dubins2; 600
    # episodes (3 seeds: final-window success 1.0 / 1.0 / 0.98; at 400
    # episodes 0.90 / 0.97 / 0.53).
    "quad2": {
        "episodes": 600,
        "env": {"distance_power": 1.0, "cone_apex_depth": 0.5},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 1e-4, "gamma": 0.98,
                 "critic_hidden": (256, 256)},
    },
}


def get(name: str) -> Config:
    """The default (tuned) config of environment ``name``."""
    if name not in envs.names():
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(envs.names())}")
    overrides = dict(_DEFAULTS[name])
    env_overrides = overrides.pop("env", {})
    ddpg_overrides = overrides.pop("ddpg", {})
    return Config(
        env=name,
        env_config=envs.make(name, **env_overrides).config,
        ddpg=dataclasses.replace(DDPGConfig(), **ddpg_overrides),
        **overrides,
    )
