"""Where do the policies settle under a constant shift? A steady-state-error check.

A deterministic policy of the state alone has no integral action. Under a
constant disturbance it comes to rest where its own command balances the
disturbance, and for a second-order system that is a finite distance from
the goal: a force f held off by a position gain K leaves an offset of about
|f| / K. If that offset exceeds the goal tolerance, no shield (however right
its estimate of f) lets the policy reach the goal.

For every seed of ``results/<env>/{nominal,dsrl,robust}`` this takes the
protocol's worst adversarial direction d (as ``dsrl_jax.evaluate`` picks it)
and replays the evaluation's 32 episodes under shifts s d for s a fraction of
rho, for three times the horizon, with the shield told the true shifted mean
(so the shield's estimate is not the cause). Per shift it reports the median
distance to the goal and speed over the last 10% of the steps (of the
replay, beyond the training horizon: a policy that drifts away after reaching
the goal shows a large distance there), and the success rate within the
env's horizon.

Run: .venv/bin/python -m experiments.diagnose_settling --env dubins2
Writes results/diagnose_settling_<env>.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import evaluate as ev
from dsrl_jax import load_policy, rollout
from dsrl_jax.experiment.machine import describe
from experiments.common import env_argument, env_dir, write_result

EPISODES = 32
FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
HORIZONS = 3  # replay length in env horizons


def settle(env, policy_fn, omega_hat, params, x0, w, steps: int) -> dict:
    """One shielded rollout of ``steps`` steps under the constant disturbance
    ``w``: success within the env's horizon, and the median goal distance and
    speed over the last 10% of the steps."""
    traj = rollout.rollout(env, policy_fn, x0, w, omega_hat, params, steps)
    dist = jax.vmap(env.goal_distance)(traj.states)
    tail = max(traj.states.shape[0] // 10, 1)
    speed = jnp.linalg.norm(jnp.diff(traj.states[-tail - 1:, :2], axis=0), axis=1) / env.config.dt
    return {"success": jnp.min(dist[: env.horizon + 1]) <= env.config.goal_tolerance,
            "tail_distance": jnp.median(dist[-tail:]), "tail_speed": jnp.median(speed),
            "violation": jnp.min(traj.barriers) < 0}


def settle_replay(env, policy_fn, omega_hat, params, x0, w) -> dict:
    """``settle`` for ``HORIZONS`` env horizons: the per-episode metrics that
    ``evaluate._episode_fn`` maps over the evaluation's episodes."""
    return settle(env, policy_fn, omega_hat, params, x0, w, HORIZONS * env.horizon)


def diagnose(env: str, modes=("nominal", "dsrl", "robust")) -> dict:
    keys = jax.random.split(ev.eval_key(), EPISODES)  # the evaluation's episodes
    out = {"env": env, "episodes": EPISODES, "horizons": HORIZONS, "modes": {}}
    out["machine"] = describe()
    for mode in modes:
        run_dir = env_dir(env) / mode
        if not (run_dir / "summary.json").exists():
            raise SystemExit(f"{run_dir} has no finished run (summary.json); "
                             f"run `python -m dsrl_jax compare --env {env}` first")
        policy = load_policy(run_dir)
        out.setdefault("config", {})[mode] = json.loads(policy.config.to_json())
        rho = policy.env.config.shift_size
        center = jnp.asarray(policy.env.disturbance_mean, jnp.float32)
        worst = ev.evaluate(policy, "adversarial", episodes=EPISODES)
        fn, rows = ev._episode_fn(policy, settle_replay), []
        for entry in worst["per_seed"]:
            seed, d = entry["seed"], jnp.asarray(entry["direction"], jnp.float32)
            row = {"seed": seed, "direction": entry["direction"], "shifts": []}
            for frac in FRACTIONS:
                shift = frac * rho * d
                m = jax.device_get(fn(policy.seed_params(seed), center + shift,
                                      jnp.tile(shift, (EPISODES, 1)), keys))
                row["shifts"].append({
                    "size": frac * rho, "success_rate": float(np.mean(m["success"])),
                    "violation_rate": float(np.mean(m["violation"])),
                    "tail_distance_median": float(np.median(m["tail_distance"])),
                    "tail_speed_median": float(np.median(m["tail_speed"]))})
            rows.append(row)
            print(f"{mode} seed {seed}: settled distance " + ", ".join(
                f"{s['size']:.2f}: {s['tail_distance_median']:.2f} m" for s in row["shifts"])
                + f" (tolerance {policy.env.config.goal_tolerance} m)", flush=True)
        out["rho"] = rho
        out["goal_tolerance"] = policy.env.config.goal_tolerance
        out["modes"][mode] = rows
    write_result(f"diagnose_settling_{env}", out)
    return out


if __name__ == "__main__":
    diagnose(env_argument(__doc__, "dubins2").env)
