"""Evaluation under distribution shift (docs/method.md, "Evaluation under distribution shift").

Every episode is a deterministic shielded rollout (``rollout.rollout``) from a
fresh initial state, under a disturbance drawn from the prior p0 whose mean is
moved by a shift:

- ``nominal``: no shift (p0 itself).
- ``adversarial``: the mean moved by rho in the worst (per seed) of at least
  16 directions spanning the env's ``shift_dims`` (a ring for two components,
  a Fibonacci sphere for three, random unit vectors beyond).
- ``random``: moved by rho in a random direction, drawn per episode.
- ``beyond``: the adversarial protocol at 2 rho (stress).
- ``refined``: a stronger adversary at rho: the worst of 64 directions, then
  projected gradient descent of the episodes' soft-min barrier value over
  the shift on the sphere of radius rho, through the differentiable rollout
  (``refine_shift``); the worse of the two by the ranking below.

"Worst" ranks directions by violation rate, then by the lowest barrier value.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import ball, hyper, rollout
from dsrl_jax.policy import load_policy

SHIFTS = ("nominal", "adversarial", "random", "beyond", "refined")
# The refined adversary: its grid of directions and its descent (the step is
# in units of the shift size, about 14 degrees at first, shrinking so the
# last steps resolve well below the 64-point grid's ~25 degree spacing).
REFINE_DIRECTIONS, REFINE_STEPS, REFINE_STEP, REFINE_DECAY = 64, 24, 0.25, 0.88
SOFTMIN_TEMPERATURE = rollout.SOFTMIN_TEMPERATURE


def shift_directions(state_size: int, dims: tuple[int, ...], count: int = 16) -> jax.Array:
    """``count`` unit vectors (count, n) spanning the components ``dims``
    (``ball.sphere_directions``)."""
    return ball.sphere_directions(state_size, dims, count)


def _episode_metrics(env, policy_fn, omega_hat, params, x0, w):
    traj = rollout.rollout(env, policy_fn, x0, w, omega_hat, params)
    h_min = jnp.min(traj.barriers)
    success = rollout.reached_goal(env, traj.states)
    return {"violation": h_min < 0, "min_h": h_min, "success": success,
            "return": jnp.sum(traj.rewards)}


# Compiled evaluation functions shared by policies whose configs differ in the
# traced hyperparameters only (``hyper.structure_key``): the points of a grid
# sweep compile their evaluation once, their shield's gains and radius passed
# as data. Another agent's actor (``actor_factory``) keeps its own.
_SHARED: dict = {}


def _shared(policy, name, build):
    """The compiled function ``name`` of the policy's structure, built once."""
    if policy._actor_factory is not None:
        cache = policy.__dict__.setdefault("_eval_compiled", {})
    else:
        cache = _SHARED.setdefault(hyper.structure_key(policy.config), {})
    if name not in cache:
        cache[name] = build()
    return cache[name]


def _bound(policy, name, build):
    """The shared function of ``name`` with this policy's shield params bound
    (cached on the policy, so one policy gets one function object)."""
    own = policy.__dict__.setdefault("_eval_episode_fns", {})
    if name not in own:
        fn, params = _shared(policy, name, build), policy.shield_params
        own[name] = lambda actor_params, omega_hat, *args: fn(actor_params, omega_hat, params,
                                                              *args)
    return own[name]


def _episode_fn(policy, metrics=_episode_metrics):
    """A jitted ``(actor_params, omega_hat, shifts, keys) -> metrics`` for the
    policy's shield, cached per policy and metrics function.

    ``metrics(env, policy_fn, omega_hat, params, x0, w)`` measures one episode
    from its initial state and disturbance (default: violation, min h, success
    and return); the episodes are those of the evaluation for the same keys.
    """
    env, make = policy.env, policy.make_actor

    def build():
        def one(actor_params, omega_hat, params, shift, k):
            s0 = env.reset(k)
            return metrics(env, make(actor_params), omega_hat, params,
                           s0.pipeline_state, s0.info["disturbance"] + shift)

        return jax.jit(jax.vmap(one, in_axes=(None, None, None, 0, 0)))

    return _bound(policy, metrics, build)


def _rollouts(policy, seed: int, shifts: jax.Array, keys: jax.Array):
    """Metrics (len(shifts),) of one episode per (shift vector, key)."""
    return _episode_fn(policy)(policy.seed_params(seed), policy.omega[seed], shifts, keys)


def soft_min(h: jax.Array, temperature: float = SOFTMIN_TEMPERATURE) -> jax.Array:
    """``rollout.soft_min`` at the refined adversary's temperature."""
    return rollout.soft_min(h, temperature)


def _refine_fn(policy):
    """A jitted ``(actor_params, omega_hat, start, keys, mask) -> best shift``
    for the policy's shield, cached per policy: projected gradient descent of
    the mean over episodes of ``soft_min`` of the barriers, over the shift on
    the sphere of ``|start|``."""
    env, make = policy.env, policy.make_actor

    def refine(actor_params, omega_hat, params, start, keys, mask):
        def objective(shift, actor_params, omega_hat, keys):
            def one(k):
                s0 = env.reset(k)
                traj = rollout.rollout(env, make(actor_params), s0.pipeline_state,
                                       s0.info["disturbance"] + shift, omega_hat, params)
                return soft_min(traj.barriers)

            return jnp.mean(jax.vmap(one)(keys))

        size = jnp.linalg.norm(start)

        def body(carry, step_size):
            shift, best, best_value = carry
            value, grad = jax.value_and_grad(objective)(shift, actor_params, omega_hat, keys)
            better = value < best_value
            best = jnp.where(better, shift, best)
            best_value = jnp.where(better, value, best_value)
            grad = jnp.where(mask & jnp.isfinite(grad), grad, 0.0)
            norm = jnp.linalg.norm(grad)
            moved = shift - step_size * size * grad / jnp.where(norm > 0, norm, 1.0)
            length = jnp.linalg.norm(moved)
            shift = jnp.where(length > 0, size * moved / jnp.where(length > 0, length, 1.0),
                              shift)
            return (shift, best, best_value), value

        steps = REFINE_STEP * REFINE_DECAY ** jnp.arange(REFINE_STEPS, dtype=start.dtype)
        (last, best, best_value), _ = jax.lax.scan(
            body, (start, start, jnp.asarray(jnp.inf, start.dtype)), steps)
        last_value = objective(last, actor_params, omega_hat, keys)
        return jnp.where(last_value < best_value, last, best)

    return _bound(policy, "refine", lambda: jax.jit(refine))


def refine_shift(policy, seed: int, start: jax.Array, keys: jax.Array) -> jax.Array:
    """The refined adversary's shift for one seed, from ``start`` (n,): the
    lowest mean soft-min barrier over the episodes of ``keys`` that the
    descent visited, of norm ``|start|`` and within the env's ``shift_dims``."""
    env = policy.env
    mask = jnp.zeros(env.state_size, bool).at[jnp.asarray(env.config.shift_dims)].set(True)
    return _refine_fn(policy)(policy.seed_params(seed), policy.omega[seed], start, keys, mask)


def _summary(m) -> dict:
    return {"violation_rate": float(np.mean(m["violation"])), "min_h": float(np.min(m["min_h"])),
            "success_rate": float(np.mean(m["success"])),
            "mean_return": float(np.mean(m["return"])), "episodes": int(np.size(m["return"]))}


def eval_key() -> jax.Array:
    """The evaluation's default key: every policy, mode and diagnosis that
    replays "the evaluation's episodes" draws them from it."""
    return jax.random.PRNGKey(1234)


def evaluate(policy, shift: str, episodes: int = 32, key=None, directions: int = 16,
             size: float | None = None) -> dict:
    """Evaluate every seed of a ``LoadedPolicy`` under one shift protocol.

    Args:
        policy: from ``dsrl_jax.load_policy``.
        shift: one of ``SHIFTS``.
        episodes: episodes per seed (per direction for adversarial/beyond).
        key: PRNG key (default ``eval_key()``: the same draws for every
            policy, so modes are compared on identical episodes).
        directions: number of candidate directions (>= 16 by protocol).
        size: override the shift size (e.g. a sweep from 0 to 2 rho).

    Returns:
        ``{"shift", "size", "per_seed": [...], "pooled": {...}, "across_seeds": {...}}``.
    """
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; valid: {', '.join(SHIFTS)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = policy.env
    key = eval_key() if key is None else key
    rho = env.config.shift_size
    if size is None:
        size = {"nominal": 0.0, "adversarial": rho, "random": rho, "beyond": 2 * rho,
                "refined": rho}[shift]
    elif not size >= 0:
        raise ValueError(f"shift size must be >= 0, got {size}")
    n, dims = env.state_size, env.config.shift_dims
    per_seed, pooled = [], []
    for seed in range(policy.num_seeds):
        if shift in ("nominal", "random"):
            if shift == "nominal":
                vecs = jnp.zeros((episodes, n))
            else:
                raw = jax.random.normal(jax.random.fold_in(key, 7), (episodes, len(dims)))
                raw = raw / jnp.linalg.norm(raw, axis=1, keepdims=True)
                vecs = jnp.zeros((episodes, n)).at[:, jnp.asarray(dims)].set(raw)
            keys = jax.random.split(key, episodes)
            m = jax.device_get(_rollouts(policy, seed, size * vecs, keys))
            entry = {"seed": seed, **_summary(m)}
        else:
            count = max(directions, REFINE_DIRECTIONS if shift == "refined" else 16)
            dirs = shift_directions(n, dims, count)
            vecs = jnp.repeat(size * dirs, episodes, axis=0)
            # The same initial states and prior draws for every direction, so
            # directions are compared on common random numbers.
            keys = jnp.tile(jax.random.split(key, episodes), (dirs.shape[0], 1))
            m = jax.device_get(_rollouts(policy, seed, vecs, keys))
            m = {k: np.asarray(v).reshape(dirs.shape[0], episodes) for k, v in m.items()}
            rank = [(float(np.mean(m["violation"][i])), -float(np.min(m["min_h"][i])))
                    for i in range(dirs.shape[0])]
            worst = max(range(dirs.shape[0]), key=lambda i: rank[i])
            m = {k: v[worst] for k, v in m.items()}
            direction = np.asarray(dirs[worst])
            entry = {"seed": seed, "direction": direction.tolist()}
            if shift == "refined" and size > 0:
                episode_keys = keys[:episodes]
                vec = refine_shift(policy, seed, size * dirs[worst], episode_keys)
                r = jax.device_get(_rollouts(policy, seed, jnp.tile(vec, (episodes, 1)),
                                             episode_keys))
                refined_rank = (float(np.mean(r["violation"])), -float(np.min(r["min_h"])))
                entry["grid_direction"] = direction.tolist()
                entry["grid"] = _summary(m)
                if refined_rank > rank[worst]:
                    m = {k: np.asarray(v) for k, v in r.items()}
                    entry["direction"] = (np.asarray(vec) / size).tolist()
            entry.update(_summary(m))
        per_seed.append(entry)
        pooled.append(m)
    pooled_m = {k: np.concatenate([np.ravel(p[k]) for p in pooled]) for k in pooled[0]}
    across = {}
    for name in ("violation_rate", "success_rate", "mean_return", "min_h"):
        vals = [e[name] for e in per_seed]
        across[name] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)),
                        "min": float(np.min(vals)), "max": float(np.max(vals))}
    return {"shift": shift, "size": size, "rho": rho, "shield": policy.shield,
            "env": policy.config.env, "per_seed": per_seed, "pooled": _summary(pooled_m),
            "across_seeds": across}


def evaluate_run(run_dir, shift: str, episodes: int = 32, policy=None,
                 shield: str | None = None) -> dict:
    """Evaluate a run folder and write ``run_dir/eval-<shift>.json``.

    Pass the run's already loaded ``policy`` to reuse its compiled rollout
    across shifts (a fresh load compiles again). ``shield`` puts the run's
    actors behind another shield mode (``LoadedPolicy.with_shield``) and
    writes ``eval-<shift>-<shield>-shield.json`` instead.
    """
    policy = load_policy(run_dir) if policy is None else policy
    name = f"eval-{shift}.json"
    if shield is not None and shield != policy.shield:
        policy = policy.with_shield(shield)
        name = f"eval-{shift}-{shield}-shield.json"
    result = evaluate(policy, shift, episodes)
    path = Path(run_dir) / name
    path.write_text(json.dumps(result, indent=2))
    return result


def direction_angle(a, b) -> float:
    """Angle in degrees between two vectors (for reports and tests)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
