"""How far from the goal do the episodes that miss it end, behind a policy's own shield
and behind the robust one?

For every shielded trained mode of ``results/<env>/`` (the robust one aside) and every
seed, this replays the evaluation's episodes without a shift (the same initial states
and prior draws as ``evaluate``) twice: behind the run's own shield and behind the
robust shield (the deployed mode ``<mode>+robust``). Per seed it reports the success
rate and, over the episodes that miss the goal, the median of the closest goal distance
reached and of the final goal distance, beside the env's goal tolerance. A miss by a few
centimetres is a policy resting at the tolerance's edge; a miss by metres is a policy
that never learned to reach the goal.

Run: .venv/bin/python -m experiments.diagnose_goal_miss --env quad
Writes results/diagnose_goal_miss_<env>.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import evaluate, load_policy, rollout
from dsrl_jax.experiment import compare
from experiments.common import ENVS, VARIANTS, env_argument, env_dir, write_result


def _goal_metrics(env, policy_fn, omega_hat, params, x0, w):
    traj = rollout.rollout(env, policy_fn, x0, w, omega_hat, params)
    d = jax.vmap(env.goal_distance)(traj.states)
    return {"closest": jnp.min(d), "final": d[-1],
            "success": rollout.reached_goal(env, traj.states)}


def seed_misses(policy, seed: int, episodes: int) -> dict:
    """One seed's unshifted evaluation episodes: success and how far the misses end."""
    keys = jax.random.split(evaluate.eval_key(), episodes)
    shifts = jnp.zeros((episodes, policy.env.state_size))
    fn = evaluate._episode_fn(policy, _goal_metrics)
    m = {k: np.asarray(v) for k, v in jax.device_get(
        fn(policy.seed_params(seed), policy.omega[seed], shifts, keys)).items()}
    miss = ~m["success"]
    out = {"seed": seed, "success_rate": float(m["success"].mean()), "misses": int(miss.sum())}
    if miss.any():
        out["miss_closest_median"] = float(np.median(m["closest"][miss]))
        out["miss_final_median"] = float(np.median(m["final"][miss]))
    return out


def diagnose(env: str, episodes: int) -> dict:
    folder = env_dir(env)
    out = {"env": env, "episodes_per_seed": episodes, "shift": "nominal", "modes": {}}
    for name, trained in compare.deployed_modes().items():
        run_dir = folder / trained
        if not (run_dir / "policy.msgpack").exists():
            continue
        own = load_policy(run_dir)
        out["goal_tolerance"] = float(own.env.config.goal_tolerance)
        out["modes"][trained] = [seed_misses(own, s, episodes) for s in range(own.num_seeds)]
        deployed = own.with_shield(compare.DEPLOY_SHIELD)
        out["modes"][name] = [seed_misses(deployed, s, episodes)
                              for s in range(own.num_seeds)]
    if not out["modes"]:
        raise FileNotFoundError(f"no shielded run folder in {folder} (run make compare ENV={env})")
    out["markdown"] = markdown(out)
    return out


def _cell(entry: dict) -> str:
    if not entry["misses"]:
        return f"{entry['success_rate']:.0%}"
    return (f"{entry['success_rate']:.0%} ({entry['miss_closest_median']:.2f} / "
            f"{entry['miss_final_median']:.2f})")


def markdown(out: dict) -> str:
    modes = list(out["modes"])
    seeds = len(out["modes"][modes[0]])
    lines = [f"`{out['env']}` without a shift, {out['episodes_per_seed']} episodes per seed: "
             "success rate, and over the episodes that miss the goal the median closest / "
             f"final goal distance (m); goal tolerance {out['goal_tolerance']:g} m.", "",
             "| shield | " + " | ".join(f"seed {s}" for s in range(seeds)) + " |",
             "|---|" + "---|" * seeds]
    lines += [f"| {mode} | " + " | ".join(_cell(e) for e in out["modes"][mode]) + " |"
              for mode in modes]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    args = env_argument(__doc__, "quad", argv, choices=ENVS + VARIANTS, episodes=32)
    out = diagnose(args.env, args.episodes)
    path = write_result(f"diagnose_goal_miss_{args.env}", out)
    print(out["markdown"])
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
