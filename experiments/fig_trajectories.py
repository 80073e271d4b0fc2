"""Paper Figs. 2, 4, 5: trajectories of the uncertainty-agnostic (nominal) policy and of
DSRL before and after convergence, under the worst shift found for the nominal policy."""

from __future__ import annotations

import argparse
import csv
import json

import jax.numpy as jnp
import numpy as np

from dsrl_jax import configs, load_policy, rollout
from dsrl_jax.experiment import compare, runner
from dsrl_jax.experiment.plots import trajectories_2d, trajectories_cone
from experiments.common import RESULTS, SEEDS, comparison, env_dir

EARLY_EPISODES = 10  # "before convergence": the first chunk of the same seeds


def early_dsrl(env: str):
    """DSRL after its first episodes: the same seeds' run stopped early."""
    run_dir = env_dir(env) / "dsrl-early"
    cfg = configs.get(env).override(shield="dsrl", episodes=EARLY_EPISODES)
    saved = run_dir / "config.json"
    current = (run_dir / "summary.json").exists() and compare.is_current(
        json.loads(saved.read_text()), cfg)
    if not current:  # missing, or made with another config (e.g. older rows)
        runner.run(cfg, run_dir, seeds=SEEDS, force=True, progress=False)
    return load_policy(run_dir)


def path_of(policy, w, seed: int = 0):
    env = policy.env
    fn = policy.actor(seed)
    x0 = jnp.asarray(env.config.start, jnp.float32)
    traj = rollout.rollout(env, fn, x0, w, policy.omega[seed], policy.shield_params)
    return np.asarray(traj.states), np.asarray(traj.barriers).min(axis=1) < 0


def main(env: str) -> None:
    res = comparison(env)
    adv = res["modes"]["nominal"]["eval"]["adversarial"]
    direction = jnp.asarray(adv["per_seed"][0]["direction"], jnp.float32)
    nominal = load_policy(env_dir(env) / "nominal")
    w = nominal.env.disturbance_mean + adv["size"] * direction
    paths, bad = {}, {}
    for label, pol in (("uncertainty-agnostic (nominal shield)", nominal),
                       (f"DSRL after {EARLY_EPISODES} episodes", early_dsrl(env)),
                       ("DSRL after convergence", load_policy(env_dir(env) / "dsrl"))):
        paths[label], bad[label] = path_of(pol, w)
    title = (f"{env}: trajectories under the worst mean shift\n"
             f"(|Δω| = {adv['size']:g}, seed 0)")
    out = RESULTS / f"fig_trajectories_{env}.png"
    if env.startswith("quad"):
        trajectories_cone(nominal.env, paths, title, out)
    else:
        trajectories_2d(nominal.env, paths, title, out, violations=bad)
    with open(RESULTS / f"fig_trajectories_{env}.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["policy", "step", *[f"x{i}" for i in range(nominal.env.state_size)],
                         "violated"])
        for label, states in paths.items():
            for t, x in enumerate(states):
                writer.writerow([label, t, *map(float, x), bool(bad[label][t])])
    print(f"wrote {out}")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="dubins1")
    main(p.parse_args().env)
