"""Why does a dsrl seed violate under the adversarial shift? A direction check.

For every seed of ``results/<env>/dsrl`` this takes the seed's worst adversarial
direction d (the evaluation protocol's, at size rho) and replays the same 32
episodes under the shift rho d with three disturbance estimates in the shield:

- the learned omega (what the evaluation reports),
- the true shifted mean ``center + rho d`` (a shield that knows the shift),
- the prior mean ``center`` (what the nominal shield assumes).

If the violations vanish with the true mean, the single learned omega simply
points elsewhere: one omega covers one direction of the ball, not all of them.

Run: .venv/bin/python -m experiments.diagnose_direction --env quad
Writes results/diagnose_direction_<env>.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import evaluate as ev
from dsrl_jax import load_policy
from experiments.common import env_argument, env_dir, write_result

EPISODES = 32


def diagnose(env: str) -> dict:
    policy = load_policy(env_dir(env) / "dsrl")
    worst = ev.evaluate(policy, "adversarial", episodes=EPISODES)
    center = jnp.asarray(policy.env.disturbance_mean, jnp.float32)
    rho = policy.env.config.shift_size
    # The evaluation's default key, so these are the evaluation's episodes.
    keys = jax.random.split(ev.eval_key(), EPISODES)
    episode_fn = ev._episode_fn(policy)
    rows = []
    for entry in worst["per_seed"]:
        seed = entry["seed"]
        d = jnp.asarray(entry["direction"], jnp.float32)
        shifts = jnp.tile(rho * d, (EPISODES, 1))
        row = {"seed": seed, "direction": entry["direction"],
               "learned_omega": np.asarray(policy.omega[seed]).tolist()}
        for name, omega in (("learned", policy.omega[seed]), ("true_mean", center + rho * d),
                            ("prior_mean", center)):
            m = jax.device_get(episode_fn(policy.seed_params(seed), omega, shifts, keys))
            row[name] = {"violation_rate": float(np.mean(m["violation"])),
                         "min_h": float(np.min(m["min_h"])),
                         "success_rate": float(np.mean(m["success"]))}
        rows.append(row)
        print(f"seed {seed}: violations with learned omega {row['learned']['violation_rate']:.0%},"
              f" with the true shifted mean {row['true_mean']['violation_rate']:.0%}, with the "
              f"prior mean {row['prior_mean']['violation_rate']:.0%}", flush=True)
    result = {"env": env, "rho": rho, "episodes": EPISODES, "seeds": rows}
    write_result(f"diagnose_direction_{env}", result)
    return result


if __name__ == "__main__":
    diagnose(env_argument(__doc__, "quad").env)
