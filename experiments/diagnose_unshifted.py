"""Why does a dsrl seed violate with no shift at all? A check of the learned omega.

For every seed of ``results/<env>/dsrl`` this replays 32 episodes with the
disturbance drawn from the prior (no shift) twice: with the shield's rows at the
learned omega (what the evaluation reports) and at the prior mean (what the
plant's disturbance averages to). If the violations vanish at the prior mean,
the learned omega itself is the cause: the rows trust a force the plant does
not have.

Run: .venv/bin/python -m experiments.diagnose_unshifted --env quad2
Writes results/diagnose_unshifted_<env>.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import load_policy
from dsrl_jax import rollout as ro
from experiments.common import env_argument, env_dir, write_result


def replay(policy, seed: int, omega_hat, episodes: int) -> dict:
    env, actor = policy.env, policy.actor(seed)

    def episode(key):
        k_x, k_w = jax.random.split(key)
        return ro.rollout(env, actor, env.sample_initial_state(k_x), env.sample_disturbance(k_w),
                          omega_hat, policy.shield_params)

    keys = jax.random.split(jax.random.PRNGKey(100 + seed), episodes)
    runs = jax.jit(jax.vmap(episode))(keys)
    h_min = np.asarray(runs.barriers).min(axis=(1, 2))
    return {"violation_rate": float((h_min < 0).mean()), "min_h": float(h_min.min())}


def main(argv=None) -> None:
    args = env_argument(__doc__, "quad2", argv, episodes=32)
    policy = load_policy(env_dir(args.env) / "dsrl")
    mean = policy.env.disturbance_mean
    seeds = []
    for seed in range(policy.num_seeds):
        omega = policy.omega[seed]
        row = {
            "seed": seed,
            "omega": np.asarray(omega).round(4).tolist(),
            "omega_distance": float(jnp.linalg.norm(omega - mean)),
            "learned_omega": replay(policy, seed, omega, args.episodes),
            "prior_mean": replay(policy, seed, mean, args.episodes),
        }
        seeds.append(row)
        print(f"seed {seed}: omega {row['omega']}: violation rate "
              f"{row['learned_omega']['violation_rate']:.2f} with it, "
              f"{row['prior_mean']['violation_rate']:.2f} with the prior mean "
              f"(min h {row['learned_omega']['min_h']:.3f} / {row['prior_mean']['min_h']:.3f})")
    payload = {"env": args.env, "episodes": args.episodes, "seeds": seeds}
    write_result(f"diagnose_unshifted_{args.env}", payload)


if __name__ == "__main__":
    main()
