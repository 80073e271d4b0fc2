"""Control-affine safety environments: a pure functional core plus a brax adapter.

Every environment is a system ``x' = f(x) + g(x) u + w`` (paper eq. noisysystem)
with box-bounded controls and barrier functions ``h_j(x) >= 0``. The functional
core (``dynamics``, ``barriers``, ``transition``) is what the CBF rows, the
shield and the worst-case search differentiate; the brax ``Env`` methods
(``reset``/``step``) wrap it so brax's wrappers and trainers accept the env.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import io
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp

# brax imports mujoco.mjx, which prints a line for each optional backend
# (warp) that is not installed; that is not the user's concern, so the
# import's stdout is dropped (errors still raise).
with contextlib.redirect_stdout(io.StringIO()):
    from brax.envs.base import Env, State, Wrapper  # noqa: F401 - for ShieldWrapper

from dsrl_jax.validate import check_fields  # noqa: E402


def rk4_step(
    field, x: jax.Array, u: jax.Array, w: jax.Array, dt: float
) -> jax.Array:
    """One classical Runge-Kutta step of ``x' = field(x, u) + w``.

    The control ``u`` and the disturbance ``w`` are held constant over the step
    (zero-order hold), which is how both are applied on a real system.
    """

    def rhs(y):
        return field(y, u) + w

    k1 = rhs(x)
    k2 = rhs(x + 0.5 * dt * k1)
    k3 = rhs(x + 0.5 * dt * k2)
    k4 = rhs(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def distance_term(offset: jax.Array, power: float) -> jax.Array:
    """``||offset||^power`` with a finite gradient at 0 (sqrt(0)' would be inf).

    ``power = 2`` is the paper's squared distance; 1 keeps a non-vanishing
    pull at the goal.
    """
    sq = jnp.sum(offset**2)
    if power == 2.0:
        return sq
    return jnp.where(sq > 0, jnp.where(sq > 0, sq, 1.0) ** (power / 2), 0.0)


def _check_len(name: str, value: Sequence[float], n: int) -> None:
    if len(value) != n:
        raise ValueError(f"{name} must have length {n}, got {len(value)}: {value!r}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Fields every environment shares. Subclasses add geometry and weights.

    Attributes:
        dt: integration step in seconds (RK4, zero-order hold on u and w).
        horizon: steps per episode.
        start: nominal initial state (length ``state_size``).
        start_spread: half-widths of the uniform box around ``start`` that
            initial states are drawn from.
        goal_tolerance: an episode succeeds when the final goal distance is
            at most this (metres).
        action_low, action_high: box bounds of the control (length m).
        disturbance_mean, disturbance_std: prior p0 of the episode disturbance
            w ~ N(mean, diag(std^2)) (length n).
        step_noise_std: std of extra i.i.d. per-step noise added to w (0: off).
        rho: Wasserstein radius of the ambiguity set (units of w).
        eval_shift: size of the mean shift used by evaluation (default rho).
        shift_dims: the components of w that move the barriers; evaluation
            shifts the prior mean in directions spanning these.
        ambiguity_dims: the components of w the ambiguity set may move (the
            learned omega, the robust shield's worst case); None: all. A
            model that is exact in some components (a position's derivative
            is the velocity) keeps them at the prior mean.
        kappa: default linear class-K gain(s) of the CBF rows.
    """

    dt: float = 0.05
    horizon: int = 200
    start: tuple[float, ...] = ()
    start_spread: tuple[float, ...] = ()
    goal_tolerance: float = 0.2
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    disturbance_mean: tuple[float, ...] = ()
    disturbance_std: tuple[float, ...] = ()
    step_noise_std: float = 0.0
    rho: float = 0.35
    eval_shift: float | None = None
    shift_dims: tuple[int, ...] = ()
    ambiguity_dims: tuple[int, ...] | None = None
    kappa: float | tuple[float, float] = 1.0

    state_size: int = dataclasses.field(default=0, init=False, repr=False)
    action_size: int = dataclasses.field(default=0, init=False, repr=False)

    def __post_init__(self):
        n, m = self.state_size, self.action_size
        check_fields(self, prefix="env.")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive finite number, got {self.dt}")
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon}")
        for name in ("start", "start_spread", "disturbance_mean", "disturbance_std"):
            _check_len(name, getattr(self, name), n)
        for name in ("action_low", "action_high"):
            _check_len(name, getattr(self, name), m)
        if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            raise ValueError(
                f"action_low must be < action_high componentwise, got "
                f"{self.action_low} and {self.action_high}"
            )
        if any(s < 0 for s in self.start_spread):
            raise ValueError(f"start_spread must be >= 0, got {self.start_spread}")
        if any(s < 0 for s in self.disturbance_std) or self.step_noise_std < 0:
            raise ValueError("disturbance_std and step_noise_std must be >= 0")
        if self.goal_tolerance <= 0:
            raise ValueError(f"goal_tolerance must be > 0, got {self.goal_tolerance}")
        if not self.rho >= 0:
            raise ValueError(f"rho (ambiguity radius) must be >= 0, got {self.rho}")
        if self.eval_shift is not None and not self.eval_shift >= 0:
            raise ValueError(f"eval_shift must be >= 0, got {self.eval_shift}")
        if not self.shift_dims or any(not 0 <= d < n for d in self.shift_dims):
            raise ValueError(f"shift_dims must be non-empty indices in [0, {n}), got "
                             f"{self.shift_dims}")
        if self.ambiguity_dims is not None and (
                not self.ambiguity_dims or any(not 0 <= d < n for d in self.ambiguity_dims)
                or len(set(self.ambiguity_dims)) != len(self.ambiguity_dims)):
            raise ValueError(f"ambiguity_dims must be None or distinct indices in [0, {n}), "
                             f"got {self.ambiguity_dims}")
        if self.ambiguity_dims is not None and not set(self.shift_dims) <= set(
                self.ambiguity_dims):
            # The evaluation's shift of size rho must be one the set contains.
            raise ValueError(f"shift_dims {self.shift_dims} must lie within ambiguity_dims "
                             f"{self.ambiguity_dims}")
        kappas = self.kappas
        if len(kappas) not in (1, 2) or any(not k > 0 for k in kappas):
            raise ValueError(f"kappa must be a positive scalar or pair, got {self.kappa}")

    @property
    def kappas(self) -> tuple[float, ...]:
        """``kappa`` as a tuple: one gain, or one per order of the barrier."""
        return self.kappa if isinstance(self.kappa, tuple) else (self.kappa,)

    @property
    def shift_size(self) -> float:
        """Evaluation shift size: ``eval_shift`` or, by default, ``rho``."""
        return self.rho if self.eval_shift is None else self.eval_shift


def components_mask(n: int, dims: Sequence[int] | None) -> jax.Array:
    """(n,) float mask: 1 on ``dims`` (every component when None), else 0."""
    if dims is None:
        return jnp.ones((n,), jnp.float32)
    return jnp.zeros((n,), jnp.float32).at[jnp.asarray(dims)].set(1.0)


class ControlAffineEnv(Env, abc.ABC):
    """A brax ``Env`` over a control-affine system with barrier functions.

    Subclasses define ``dynamics``, ``barriers``, ``relative_degrees``,
    ``observation``, ``reward`` and ``goal_distance``. The disturbance of an
    episode is drawn from the prior at ``reset`` and kept in
    ``state.info["disturbance"]``; ``step`` reads it from there, so a caller
    (evaluation, the worst-case search) may overwrite it before stepping.
    """

    name: str = "base"
    config_cls: type[EnvConfig] = EnvConfig
    # Whether w enters the input matrix (``disturbed_dynamics``): the rows'
    # A then depends on w, and the robust rows take their worst case over
    # the ball through the action (``dsrl_jax.rows.robust``).
    control_uncertain: bool = False
    # Components of w whose rows' w-gradient keeps one sign over the action box
    # at every state (``rows.robust.cube_vertices`` enumerates one face of them).
    sign_fixed_dims: tuple[int, ...] = ()

    def __init__(self, config: EnvConfig):
        if not isinstance(config, self.config_cls):
            raise TypeError(f"{type(self).__name__} needs a {self.config_cls.__name__}")
        self.config = config

    # ----- functional core (override) --------------------------------------
    @abc.abstractmethod
    def dynamics(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Drift ``f(x)`` (n,) and input matrix ``g(x)`` (n, m)."""

    @abc.abstractmethod
    def barriers(self, x: jax.Array) -> jax.Array:
        """Barrier values ``h(x)`` (k,); the safe set is ``h >= 0``."""

    @property
    @abc.abstractmethod
    def relative_degrees(self) -> tuple[int, ...]:
        """Relative degree (1 or 2) of each barrier with respect to u."""

    @abc.abstractmethod
    def observation(self, x: jax.Array) -> jax.Array:
        """What the policy sees of the physical state."""

    @abc.abstractmethod
    def reward(self, x: jax.Array, u: jax.Array, x_next: jax.Array) -> jax.Array:
        """Scalar reward of the transition ``x --u--> x_next``."""

    @abc.abstractmethod
    def goal_distance(self, x: jax.Array) -> jax.Array:
        """Distance to the goal used for the success criterion (metres)."""

    # ----- derived functional pieces ---------------------------------------
    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def state_size(self) -> int:
        return self.config.state_size

    @property
    def action_size(self) -> int:
        return self.config.action_size

    @property
    def num_barriers(self) -> int:
        return len(self.relative_degrees)

    @property
    def action_low(self) -> jax.Array:
        return jnp.asarray(self.config.action_low, dtype=jnp.float32)

    @property
    def action_high(self) -> jax.Array:
        return jnp.asarray(self.config.action_high, dtype=jnp.float32)

    @property
    def disturbance_mean(self) -> jax.Array:
        return jnp.asarray(self.config.disturbance_mean, dtype=jnp.float32)

    @property
    def disturbance_std(self) -> jax.Array:
        return jnp.asarray(self.config.disturbance_std, dtype=jnp.float32)

    @property
    def ambiguity_mask(self) -> jax.Array:
        """(n,) 1 on the components of w the ambiguity set may move, else 0."""
        return components_mask(self.state_size, self.config.ambiguity_dims)

    def disturbed_dynamics(self, x: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Drift and input matrix under the disturbance w: ``(f(x) + w, g(x))``,
        the additive disturbance of paper eq. noisysystem. An env whose w
        enters the input matrix overrides this, ``transition`` and
        ``control_uncertain``; the rows are built from this method."""
        f, g = self.dynamics(x)
        return f + w, g

    def vector_field(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """Undisturbed ``f(x) + g(x) u``."""
        f, g = self.dynamics(x)
        return f + g @ u

    def transition(self, x: jax.Array, u: jax.Array, w: jax.Array) -> jax.Array:
        """RK4 step of ``x' = f + g u + w`` over ``dt``; differentiable in all args.

        ``u`` is used as given (no clipping) so gradients are exact; ``step``
        clips to the action box before calling this.
        """
        self._check_action(u)
        return rk4_step(self.vector_field, x, u, w, self.config.dt)

    def sample_disturbance(self, key: jax.Array) -> jax.Array:
        """One draw of the episode disturbance from the prior p0."""
        eps = jax.random.normal(key, (self.state_size,), dtype=jnp.float32)
        return self.disturbance_mean + self.disturbance_std * eps

    def sample_initial_state(self, key: jax.Array) -> jax.Array:
        start = jnp.asarray(self.config.start, dtype=jnp.float32)
        spread = jnp.asarray(self.config.start_spread, dtype=jnp.float32)
        return start + spread * jax.random.uniform(
            key, (self.state_size,), minval=-1.0, maxval=1.0
        )

    def _check_action(self, u: jax.Array) -> None:
        if jnp.shape(u) != (self.action_size,):
            raise ValueError(
                f"{self.name}: action must have shape ({self.action_size},), got "
                f"{jnp.shape(u)} (vmap over batch axes instead of passing a batch)"
            )

    # ----- brax Env interface ----------------------------------------------
    @property
    def observation_size(self) -> int:
        return int(self.observation(jnp.zeros(self.state_size)).shape[-1])

    @property
    def backend(self) -> str:
        return "jax"

    def reset(self, rng: jax.Array) -> State:
        key_x, key_w, key_noise = jax.random.split(rng, 3)
        x = self.sample_initial_state(key_x)
        w = self.sample_disturbance(key_w)
        zero = jnp.zeros((), dtype=x.dtype)  # reward and done in the state's dtype, as step
        return State(
            pipeline_state=x,
            obs=self.observation(x),
            reward=zero,
            done=zero,
            metrics=self._metrics(x),
            info={"disturbance": w, "noise_key": key_noise},
        )

    def advance(self, x: jax.Array, u: jax.Array, w: jax.Array, noise_key=None) -> jax.Array:
        """The plant's step: the actuator saturates u to the box, the
        disturbance w (plus ``step_noise_std`` noise drawn from ``noise_key``
        when that is on) is held over the step. Training (``step``),
        evaluation and the worst-case search all step through this."""
        u = jnp.clip(u, self.action_low, self.action_high)
        if self.config.step_noise_std > 0:
            if noise_key is None:
                raise ValueError(f"{self.name}: step_noise_std > 0 needs a noise key")
            w = w + self.config.step_noise_std * jax.random.normal(noise_key, w.shape, w.dtype)
        return self.transition(x, u, w)

    def step(self, state: State, action: jax.Array) -> State:
        """brax's step. The action takes the state's dtype, so reset and step
        return the same dtypes also under x64 (brax's wrappers scan over them);
        ``metrics`` and ``info`` keep the keys a wrapper added (updated, not
        replaced)."""
        self._check_action(action)
        x = state.pipeline_state
        action = jnp.asarray(action).astype(x.dtype)
        info = dict(state.info)
        sub = None
        if self.config.step_noise_std > 0:
            key, sub = jax.random.split(state.info["noise_key"])
            info["noise_key"] = key
        x_next = self.advance(x, action, state.info["disturbance"], sub)
        u = jnp.clip(action, self.action_low, self.action_high)
        return state.replace(
            pipeline_state=x_next,
            obs=self.observation(x_next),
            reward=self.reward(x, u, x_next),
            done=jnp.zeros_like(state.done),
            metrics={**state.metrics, **self._metrics(x_next)},
            info=info,
        )

    def _metrics(self, x: jax.Array) -> dict[str, jax.Array]:
        """Per-step safety metrics; brax's ``EpisodeWrapper`` sums them over
        an episode, so ``violation`` becomes its count of unsafe steps."""
        h_min = jnp.min(self.barriers(x))
        return {
            "h_min": h_min,
            "goal_distance": self.goal_distance(x),
            "violation": (h_min < 0).astype(x.dtype),
        }


def plant_of(env, wrapper: str) -> ControlAffineEnv:
    """The dsrl_jax env under ``env`` (itself, or what brax wrappers wrap);
    a TypeError naming ``wrapper`` for any other env."""
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    if not isinstance(base, ControlAffineEnv):
        raise TypeError(f"{wrapper} needs a dsrl_jax env, got {type(base).__name__}")
    return base
