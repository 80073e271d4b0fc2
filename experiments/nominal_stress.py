"""Where the nominal shield's violations without a shift come from.

The ``nominal`` shield's rows use the prior's mean. Each episode's disturbance
is a draw from the prior (std 0.03 per component by default), so even
"without a shift" the rows are off by that draw. This script flies aggressive
proportional-derivative controllers towards random targets placed so that the
straight path meets the barrier (gains kp in [0.5, 4], kd in [0, 2]; the
Dubins cars rotate the world-frame command into the body frame, the
quadcopters add gravity) from each env's start through the nominal shield of
its default config, once with the true disturbance equal to the rows' (no
mismatch) and once drawn from the prior, and counts the episodes that cross
h = 0 and those with an infeasible QP. The barrier is also reported as a
distance: the worst penetration ``-h / ||grad_p h||`` in metres.

Run: .venv/bin/python -m experiments.nominal_stress [--episodes 512]
Writes results/nominal_stress.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import configs
from dsrl_jax import rollout as ro
from dsrl_jax import shield as shield_lib
from experiments.common import ENVS, write_result


def penetration(env, states: jax.Array) -> jax.Array:
    """Worst depth (m) inside the unsafe set: max over steps of -h / ||dh/dp||, 0 if safe."""
    position = len(env.config.goal)  # the position components lead the state

    def depth(x):
        h, jac = env.barriers(x), jax.jacfwd(env.barriers)(x)
        norm = jnp.linalg.norm(jac[:, :position], axis=-1)
        return jnp.max(jnp.maximum(-h, 0.0) / jnp.maximum(norm, 1e-6))

    return jnp.max(jax.vmap(depth)(states))


# Targets (relative to the goal) whose straight path from the start meets the
# obstacle (Dubins) or leaves the cone (quadcopters).
TARGET_BOX = {"dubins": ((-4.0, -4.0), (1.0, 1.0)),
              "quad": ((-3.0, -3.0, -0.5), (3.0, 3.0, 1.0))}


# The paper's continuous-time rows, for contrast with dubins2's sampled-data rows.
CONTRASTS = (("dubins2", {"discrete_time_margin": False}),)


def pd_controller(env, target, kp, kd):
    """A PD law on the observation (goal offset first, then angle / rates)."""
    lo, hi = env.action_low, env.action_high
    if env.name.startswith("dubins"):
        def policy(obs):
            offset, s, c = obs[:2], obs[2], obs[3]
            velocity = obs[4:6] if env.name == "dubins2" else jnp.zeros(2)
            world = kp * (target - offset) - kd * velocity
            body = jnp.array([[c, s], [-s, c]]) @ world
            turn = -obs[6:7] if env.name == "dubins2" else jnp.zeros(1)
            return jnp.clip(jnp.concatenate([body, turn]), lo, hi)
    else:
        lift = jnp.array([0.0, 0.0, env.config.gravity])

        def policy(obs):
            offset = obs[:3]
            velocity = obs[3:6] if env.name == "quad2" else jnp.zeros(3)
            return jnp.clip(lift + kp * (target - offset) - kd * velocity, lo, hi)
    return policy


def stress(name: str, episodes: int, seed: int = 0, **env_overrides) -> dict:
    """Both disturbance cases for env ``name`` (default config, plus overrides
    of its env fields, e.g. ``discrete_time_margin=False``)."""
    config = configs.get(name)
    if env_overrides:
        config = config.override(**{f"env.{k}": v for k, v in env_overrides.items()})
    env = config.make_env()
    params = shield_lib.ShieldParams(mode="nominal", kappa=config.kappa, rho=0.0)
    omega_hat = env.disturbance_mean
    family = "quad" if name.startswith("quad") else "dubins"
    box_lo, box_hi = (jnp.asarray(b) for b in TARGET_BOX[family])

    def episode(key, from_prior):
        k_x, k_w, k_t, k_p, k_d = jax.random.split(key, 5)
        x0 = env.sample_initial_state(k_x)
        w = jnp.where(from_prior, env.sample_disturbance(k_w), omega_hat)
        target = jax.random.uniform(k_t, box_lo.shape, minval=box_lo, maxval=box_hi)
        kp = jax.random.uniform(k_p, (), minval=0.5, maxval=4.0)
        kd = jax.random.uniform(k_d, (), minval=0.0, maxval=2.0)
        run = ro.rollout(env, pd_controller(env, target, kp, kd), x0, w, omega_hat, params)
        return (jnp.min(run.barriers), jnp.any(run.infeasible), penetration(env, run.states))

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    out = {"env": name, "episodes": episodes, "env_overrides": env_overrides,
           "prior_std": list(env.config.disturbance_std)}
    if hasattr(env.config, "cone_nappes"):  # which glide-slope barrier it flew against
        out["cone_nappes"] = env.config.cone_nappes
    for label, from_prior in (("no_mismatch", False), ("prior_draws", True)):
        h_min, infeasible, depth = (np.asarray(v) for v in jax.jit(jax.vmap(
            episode, in_axes=(0, None)))(keys, from_prior))
        out[label] = {
            "crossing_episodes": float(np.mean(h_min < 0)),
            "infeasible_episodes": float(np.mean(infeasible)),
            "crossing_with_feasible_qp": float(np.mean((h_min < 0) & ~infeasible)),
            "worst_h": float(h_min.min()),
            "worst_penetration_m": float(depth.max()),
        }
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--episodes", type=int, default=512)
    args = parser.parse_args(argv)
    results = []
    print(f"{'env':8} {'disturbance':12} {'crossing':>9} {'infeasible':>10} "
          f"{'worst h':>9} {'depth (m)':>9}")
    cases = [(name, {}) for name in args.envs]
    cases += [case for case in CONTRASTS if case[0] in args.envs]
    for name, overrides in cases:
        out = stress(name, args.episodes, **overrides)
        results.append(out)
        tag = name + "".join(f" {k}={v}" for k, v in overrides.items())
        for label in ("no_mismatch", "prior_draws"):
            r = out[label]
            print(f"{tag:8} {label:12} {r['crossing_episodes']:9.3f} "
                  f"{r['infeasible_episodes']:10.3f} {r['worst_h']:9.4f} "
                  f"{r['worst_penetration_m']:9.4f}", flush=True)
    payload = {"results": results}
    write_result("nominal_stress", payload)


if __name__ == "__main__":
    main()
