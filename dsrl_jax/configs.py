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
from typing import Any

from dsrl_jax import envs
from dsrl_jax.envs.base import EnvConfig
from dsrl_jax.learner import DDPGConfig
from dsrl_jax.shield import MODES, ShieldParams
from dsrl_jax.validate import check_fields

# The layout of a saved config.json. A stored config of an older version is
# migrated step by step where ``MIGRATIONS`` says what the newer fields meant
# under the older code; any other version is refused (its run was made by
# other code), never silently reinterpreted.
SCHEMA_VERSION = 8


def _from_schema_2(data: dict) -> dict:
    """Schema 3 added the quadcopters' ``cone_nappes``; before, every quad
    barrier was the paper's double cone (2). A schema-2 config stored before
    the omega objectives existed learned omega by the return (``"return"``,
    256 replay states unused)."""
    data = {"omega_objective": "return", "omega_states": 256, **data}
    if data.get("env") in ("quad", "quad2") and isinstance(data.get("env_config"), dict):
        data["env_config"] = {**data["env_config"], "cone_nappes": 2}
    return data


def _from_schema_3(data: dict) -> dict:
    """Schema 4 added ``omega_cvar``; before, the slack objective averaged over
    every replay state (1)."""
    return {**data, "omega_cvar": 1.0}


def _from_schema_4(data: dict) -> dict:
    """Schema 5 added ``train_shift``; before, training episodes drew their
    disturbance from the prior alone (0)."""
    return {**data, "train_shift": 0.0}


def _from_schema_5(data: dict) -> dict:
    """Schema 6 added ``omega_shifts``, read by the margin objective only, which
    no older run learned by: the default (32) changes nothing there."""
    return {**data, "omega_shifts": 32}


def _from_schema_6(data: dict) -> dict:
    """Schema 7 added ``omega_shift_share``; before, the margin objective took the
    soft-min over every rollout (0)."""
    return {**data, "omega_shift_share": 0.0}


def _from_schema_7(data: dict) -> dict:
    """Schema 8 added ``omega_final_steps`` and ``omega_final_scale``; before,
    the last episode's ascent was an ordinary one (0 steps)."""
    return {**data, "omega_final_steps": 0, "omega_final_scale": 4}


# version -> the function that turns a stored dict of that version into the next.
MIGRATIONS = {2: _from_schema_2, 3: _from_schema_3, 4: _from_schema_4, 5: _from_schema_5,
              6: _from_schema_6, 7: _from_schema_7}
# The margin objective's default share of its rollouts (``omega_shift_share``):
# the soft-min over every rollout.
MARGIN_SHARE = 0.0
# A replay buffer larger than this per seed is refused before compiling, with
# its size in the message, rather than failing in the allocator.
MAX_BUFFER_GIB = 8
# The names of omega's ascent objectives; dro.OBJECTIVES implements each
# (dro depends on this module, so the names live here).
OMEGA_OBJECTIVES = ("return", "slack", "critic", "margin")


@dataclasses.dataclass(frozen=True)
class Config:
    """One training run (all seeds share it).

    Attributes:
        env: environment name (``dsrl_jax.envs.names()``).
        env_config: the environment's config (None: its defaults).
        shield: shield mode, one of ``dsrl_jax.shield.MODES``.
        episodes: training episodes.
        chunk_episodes: episodes per compiled chunk; the host logs, shows
            progress and checkpoints between chunks.
        warmup_steps: env steps with uniformly random actions and no updates.
        buffer_capacity: replay capacity (static).
        ddpg: learner hyperparameters.
        omega_lr: ascent step alpha of paper eq. GAupdate (units of w when
            ``omega_normalize``); must be > 0.
        omega_steps: ascent steps at the end of each episode (dsrl only).
        omega_samples: prior samples w0 (from the buffer) per ascent step of
            ``return``: its rollouts.
        omega_objective: what the ascent maximises, a key of
            ``dro.OBJECTIVES``: ``return`` (the paper's eq. loss),
            ``slack`` (the shield's correction over replay states),
            ``critic`` (the critic's value of the shielded action there) or
            ``margin`` (the soft-min barrier value of shielded rollouts whose
            plants are shifted by rho in directions spread over the sphere).
        omega_states: replay states per ascent step of ``slack`` and ``critic``.
        omega_shifts: shifted plants per ascent step of ``margin``: its
            rollouts, one per direction of a randomly turned set spread over
            the sphere of radius rho (``ball.rotated_directions``).
        omega_shift_share: the share beta in [0, 1] of those rollouts that
            ``margin`` averages over, those whose plants come closest to the
            barrier (CVaR_beta of the rollouts' soft-min barrier values,
            ``dro.lower_tail_mean``); 0 (the default) is the soft-min over
            every rollout. ``margin`` only.
        omega_cvar: the share beta in (0, 1] of those states that ``slack``
            averages over, those the shield corrects most (CVaR_beta,
            ``dro.upper_tail_mean``); 1 is the plain mean. ``slack`` only.
        omega_normalize: normalised-gradient ascent (see ``dro.ascent_step``).
        omega_final_steps: ascent steps K that replace the last episode's
            ascent, against the final policy (dsrl only;
            ``dro.make_worst_case``'s ``finish``): all on one fixed sample of
            the objective, the step decaying linearly from ``omega_lr`` to
            ``omega_lr / K``, the best iterate kept, and the last episode's
            ``omega_loss`` is the objective there on that sample; 0 (the
            default): the last episode ascends like the others.
        omega_final_scale: that fixed sample is this many times an ordinary
            ascent step's (``omega_samples``, ``omega_states`` and
            ``omega_shifts`` times it): one sample stands in for the
            expectation the episodes' fresh samples average over.
        eval_episodes: deterministic evaluation rollouts per training episode
            (their success and violations are the run's reported figures).
        train_shift: the training plants' spread of mean shifts, as a share
            of rho: each training episode adds to its prior draw a shift drawn
            uniformly from the ball of radius ``train_shift * rho`` on the
            env's ``shift_dims`` (0: the prior alone, as in the paper). The
            ball is the designer's; a policy that never met a force of that
            size cannot have learned to hold against one.
    """

    env: str = "dubins1"
    env_config: EnvConfig | None = None
    shield: str = "nominal"
    episodes: int = 100
    chunk_episodes: int = 10
    warmup_steps: int = 1000
    buffer_capacity: int = 50_000
    ddpg: DDPGConfig = DDPGConfig()
    omega_lr: float = 0.05
    omega_steps: int = 1
    omega_samples: int = 4
    omega_objective: str = "return"
    omega_states: int = 256
    omega_cvar: float = 1.0
    omega_shifts: int = 32
    omega_shift_share: float = MARGIN_SHARE
    omega_normalize: bool = True
    omega_final_steps: int = 0
    omega_final_scale: int = 4
    eval_episodes: int = 1
    train_shift: float = 0.0

    def __post_init__(self):
        check_fields(self)
        if self.env not in envs.names():
            raise ValueError(f"unknown env {self.env!r}; valid: {', '.join(envs.names())}")
        if self.env_config is None:
            object.__setattr__(self, "env_config", envs.make(self.env).config)
        elif not isinstance(self.env_config, envs.ENVIRONMENTS[self.env].config_cls):
            raise ValueError(f"env_config must be a {self.env} config")
        if self.shield not in MODES:
            raise ValueError(f"unknown shield {self.shield!r}; valid: {', '.join(MODES)}")
        if self.omega_objective not in OMEGA_OBJECTIVES:
            raise ValueError(f"unknown omega_objective {self.omega_objective!r}; valid: "
                             f"{', '.join(OMEGA_OBJECTIVES)}")
        for name in ("episodes", "chunk_episodes", "buffer_capacity", "omega_samples",
                     "omega_states", "omega_shifts", "omega_final_scale", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not 0.0 < self.omega_cvar <= 1.0:
            raise ValueError(f"omega_cvar must be in (0, 1], got {self.omega_cvar}")
        if self.omega_cvar < 1.0 and self.omega_objective != "slack":
            raise ValueError(f"omega_cvar {self.omega_cvar} applies to the slack objective "
                             f"only, not {self.omega_objective!r}")
        if not 0.0 <= self.omega_shift_share <= 1.0:
            raise ValueError(f"omega_shift_share must be in [0, 1], got {self.omega_shift_share}")
        if self.omega_shift_share != MARGIN_SHARE and self.omega_objective != "margin":
            raise ValueError(f"omega_shift_share {self.omega_shift_share} applies to the margin "
                             f"objective only, not {self.omega_objective!r}")
        if not (math.isfinite(self.train_shift) and self.train_shift >= 0):
            raise ValueError(f"train_shift (a share of rho) must be finite and >= 0, got "
                             f"{self.train_shift}")
        if self.omega_steps < 0:
            raise ValueError(f"omega_steps must be >= 0, got {self.omega_steps}")
        if self.omega_final_steps < 0:
            raise ValueError(f"omega_final_steps must be >= 0, got {self.omega_final_steps}")
        env = self.make_env()
        per_step = 2 * env.observation_size + 3 * env.state_size + 2 * env.action_size + 2
        buffer_gib = self.buffer_capacity * per_step * 4 / 2**30
        if buffer_gib > MAX_BUFFER_GIB:
            raise ValueError(f"buffer_capacity {self.buffer_capacity} needs {buffer_gib:.0f} GiB "
                             f"per seed for its float32 transitions (at most {MAX_BUFFER_GIB})")
        if self.warmup_steps < self.ddpg.batch_size:
            raise ValueError(f"warmup_steps ({self.warmup_steps}) must be >= ddpg.batch_size "
                             f"({self.ddpg.batch_size}) so the first update has a full batch")
        if not (math.isfinite(self.omega_lr) and self.omega_lr > 0):
            raise ValueError(f"omega_lr (ascent step) must be > 0, got {self.omega_lr}: the "
                             "ascent maximises the loss, a negative step would minimise it")

    # ----- derived values ----------------------------------------------------
    def make_env(self):
        return envs.ENVIRONMENTS[self.env](self.env_config)

    @property
    def kappa(self):
        """The CBF rows' class-K gain(s): the env's ``kappa``."""
        return self.env_config.kappa

    @property
    def rho(self) -> float:
        """The ambiguity ball's radius: the env's ``rho``."""
        return self.env_config.rho

    @property
    def shield_params(self) -> ShieldParams:
        """The shield of this run: its mode, gains and ball radius."""
        return ShieldParams(mode=self.shield, kappa=self.kappa, rho=self.rho)

    # ----- (de)serialisation and overrides --------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA_VERSION, **dataclasses.asdict(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """The config a ``to_dict`` wrote; another schema version is refused."""
        data = dict(data)
        version = data.pop("schema", None)
        while version in MIGRATIONS and version != SCHEMA_VERSION:
            data, version = MIGRATIONS[version](data), version + 1
        if version != SCHEMA_VERSION:
            raise ValueError(f"config schema {version!r} is not this version's "
                             f"({SCHEMA_VERSION}); its run was made by other code, retrain it")
        if data.get("env") not in envs.names():
            raise ValueError(f"unknown env {data.get('env')!r}; valid: {', '.join(envs.names())}")
        env_cls = envs.ENVIRONMENTS[data["env"]].config_cls
        data["env_config"] = _build(env_cls, data.get("env_config"))
        data["ddpg"] = _build(DDPGConfig, data.get("ddpg"))
        return _build(cls, data)

    def override(self, **dotted: Any) -> Config:
        """Replace fields by dotted name: ``episodes``, ``ddpg.actor_lr``, ``env.dt``."""
        flat = dataclasses.asdict(self)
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
        return Config.from_dict({"schema": SCHEMA_VERSION, **flat})


def _tupled(value):
    if isinstance(value, list):
        return tuple(_tupled(v) for v in value)
    return value


def _build(cls, values: dict[str, Any]):
    """``cls`` from a stored dict that must name exactly its fields."""
    if not isinstance(values, dict):
        raise ValueError(f"{cls.__name__} must be stored as a mapping, got {type(values).__name__}")
    init = {f.name for f in dataclasses.fields(cls) if f.init}
    derived = {f.name for f in dataclasses.fields(cls) if not f.init}  # written, not read
    unknown, missing = sorted(set(values) - init - derived), sorted(init - set(values))
    if unknown or missing:
        raise ValueError(f"{cls.__name__}: unknown fields {unknown}, missing fields {missing}")
    return cls(**{k: v if dataclasses.is_dataclass(v) else _tupled(v)
                  for k, v in values.items() if k in init})


def field_names(config: Config) -> list[str]:
    """Every overridable field as a dotted name."""
    out = [f.name for f in dataclasses.fields(config) if f.name not in ("env_config", "ddpg")]
    out += [f"env.{f.name}" for f in dataclasses.fields(config.env_config) if f.init]
    out += [f"ddpg.{f.name}" for f in dataclasses.fields(config.ddpg)]
    return out


# Tuned per env; the reasons, with the tuning runs' figures, are in
# docs/method.md ("Tuned training defaults"). Shared by all: distance_power 1
# (the paper's squared distance makes the pull vanish near the goal, so
# policies stall short of the tolerance), noise 0.2, gradient clip 10, and a
# critic wider than the actor (critic precision near the goal decides whether
# the policy settles inside the tolerance).
_DEFAULTS: dict[str, dict[str, Any]] = {
    "dubins1": {
        "episodes": 150,
        "env": {"goal_tolerance": 0.3, "distance_power": 1.0},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 3e-4,
                 "critic_hidden": (256, 256)},
    },
    # dubins1's settings among three discs (envs.dubins.THREE_DISCS).
    "dubins1_discs": {
        "episodes": 150,
        "env": {"goal_tolerance": 0.3, "distance_power": 1.0},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 3e-4,
                 "critic_hidden": (256, 256)},
    },
    # Second order: dt 0.1 over 100 steps (the same 10 s, kappa*dt = 0.1) halves
    # the steps the value has to propagate over; gamma 0.98 and actor lr 1e-4
    # against a late collapse at 3e-4; a wider start box (the obstacle still
    # blocks the straight line from every start) for state coverage; TD3's twin
    # critics, target smoothing and policy delay. The paper's step cost s is a
    # minimum-time cost: under a fixed horizon a cost on every step is a
    # constant, so it is charged only outside the goal tolerance.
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
    # dh/dx = 0 and the discrete-time margin makes the row infeasible. kappa 2
    # (kappa*dt = 0.1): with kappa 1 the dsrl and robust rows (the margin plus
    # 2 |M r| rho) forbid the last 0.3 m of the descent.
    "quad": {
        "episodes": 200,
        "env": {"distance_power": 1.0, "cone_apex_depth": 0.5, "kappa": 2.0},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 3e-4,
                 "critic_hidden": (128, 128)},
    },
    # quad's settings; the ascent step keeps quad's ratio to the radius
    # (0.05 / 0.35), as its ball is in units of gain.
    "quad_gain": {
        "episodes": 200,
        "omega_lr": 0.007,
        "env": {"distance_power": 1.0, "cone_apex_depth": 0.5, "kappa": 2.0},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 3e-4,
                 "critic_hidden": (128, 128)},
    },
    # The sampled-data shield with its 0.5 s lateral lookahead (the env's
    # default; without it intermediate policies fly into states where no box
    # action keeps the row) and the apex 0.5 m below the landing site (at the
    # apex the rows lose their authority); gamma 0.98, actor lr 1e-4 and a
    # 256x256 critic as for dubins2.
    "quad2": {
        "episodes": 600,
        "env": {"distance_power": 1.0, "cone_apex_depth": 0.5},
        "ddpg": {"noise_std": 0.2, "grad_clip_norm": 10.0, "actor_lr": 1e-4, "gamma": 0.98,
                 "critic_hidden": (256, 256)},
    },
    # The closed-form probe (envs/probe.py): small networks, seconds to train.
    "probe": {
        "episodes": 40, "chunk_episodes": 10, "warmup_steps": 80, "buffer_capacity": 2000,
        "ddpg": {"actor_hidden": (16,), "critic_hidden": (32, 32), "batch_size": 32,
                 "noise_std": 0.3},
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
