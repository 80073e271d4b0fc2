"""Where the quad2 shield runs out of authority: a stress test of the HOCBF gains.

The sampled-data row keeps h >= 0 whenever its QP is feasible (tests/test_cbf.py).
Under the action box it need not be: a state moving fast along the cone can
have psi~ > 0 and no box action that keeps the row. This script flies 512
aggressive PD controllers (gains kp in [0.5, 4], kd in [0.2, 3], targets in a box
that reaches outside the cone) from the quad2 start through the nominal shield,
with no disturbance, and counts the episodes with an infeasible QP and those
that cross h = 0, for several class-K gains (k1, k2). It also reports where the
first infeasible step happens (radius, height above the apex, speeds).

Run: .venv/bin/python -m experiments.quad2_feasibility [--gains 1,1 0.5,0.5 ...]
Writes results/quad2_feasibility.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import envs
from dsrl_jax import rollout as ro
from dsrl_jax import shield as shield_lib
from experiments.common import write_result

DEFAULT_GAINS = ("1,1", "0.5,0.5", "0.5,2", "0.25,1", "0.1,1")


def pd_policy(target, kp, kd, gravity):
    def policy(obs):
        offset, velocity = obs[:3], obs[3:]
        return jnp.array([0.0, 0.0, gravity]) + kp * (target - offset) - kd * velocity

    return policy


def stress(gains, episodes: int, apex_depth: float, lookahead: float = 0.0,
           seed: int = 0) -> dict:
    env = envs.make("quad2", cone_apex_depth=apex_depth, kappa=gains,
                    lateral_lookahead=lookahead)
    params = shield_lib.ShieldParams(mode="nominal", kappa=gains, rho=0.0)
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    targets = jax.random.uniform(keys[0], (episodes, 3), minval=jnp.array([-3.0, -3.0, -0.5]),
                                 maxval=jnp.array([3.0, 3.0, 1.0]))
    kps = jax.random.uniform(keys[1], (episodes,), minval=0.5, maxval=4.0)
    kds = jax.random.uniform(keys[2], (episodes,), minval=0.2, maxval=3.0)
    zero = jnp.zeros((6,), jnp.float32)

    def episode(key, target, kp, kd):
        x0 = env.sample_initial_state(key)
        policy = pd_policy(target, kp, kd, env.config.gravity)
        return ro.rollout(env, policy, x0, zero, zero, params)

    runs = jax.jit(jax.vmap(episode))(jax.random.split(keys[3], episodes), targets, kps, kds)
    infeasible = np.asarray(runs.infeasible)
    h_min = np.asarray(runs.barriers).min(axis=(1, 2))
    where = []
    apex = np.asarray(env.config.apex)
    for e in np.flatnonzero(infeasible.any(axis=1)):
        x = np.asarray(runs.states[e, int(np.argmax(infeasible[e]))])
        r, v = x[:3] - apex, x[3:]
        radius = float(np.hypot(r[0], r[1]))
        radial = r[:2] / max(radius, 1e-9)
        where.append((radius, r[2], float(v[:2] @ radial),
                      abs(float(radial[0] * v[1] - radial[1] * v[0])), v[2]))
    quantiles = (np.quantile(np.asarray(where), [0.1, 0.5, 0.9], axis=0).round(2).tolist()
                 if where else [])
    return {
        "kappa": list(gains),
        "lateral_lookahead": lookahead,
        "episodes": episodes,
        "infeasible_episodes": float(infeasible.any(axis=1).mean()),
        "violating_episodes": float((h_min < 0).mean()),
        "worst_h": float(h_min.min()),
        "first_infeasible_state_quantiles_10_50_90": {
            "columns": ["radius", "height_above_apex", "v_radial", "v_tangential", "v_z"],
            "rows": quantiles,
        },
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gains", nargs="+", default=list(DEFAULT_GAINS),
                        help="class-K gain pairs k1,k2")
    parser.add_argument("--episodes", type=int, default=512)
    parser.add_argument("--apex-depth", type=float, default=0.5)
    parser.add_argument("--lookaheads", nargs="+", type=float, default=[0.0, 0.5],
                        help="Quad2Config.lateral_lookahead values (seconds)")
    args = parser.parse_args(argv)
    results = []
    print(f"{'k1':>5} {'k2':>5} {'L':>5} {'infeasible':>11} {'crossing':>9} {'worst h':>8}")
    for lookahead in args.lookaheads:
        for text in args.gains:
            k1, k2 = (float(v) for v in text.split(","))
            out = stress((k1, k2), args.episodes, args.apex_depth, lookahead)
            results.append(out)
            print(f"{k1:5.2f} {k2:5.2f} {lookahead:5.2f} {out['infeasible_episodes']:11.3f} "
                  f"{out['violating_episodes']:9.3f} {out['worst_h']:8.3f}", flush=True)
    payload = {"apex_depth": args.apex_depth,
               "cone_nappes": envs.make("quad2").config.cone_nappes, "results": results}
    write_result("quad2_feasibility", payload)


if __name__ == "__main__":
    main()
