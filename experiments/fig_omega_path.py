"""Beyond the paper: the learned worst-case ω, episode by episode, inside the ball."""

from __future__ import annotations

import argparse

import numpy as np

from dsrl_jax import load_policy
from dsrl_jax.experiment.plots import omega_path
from dsrl_jax.experiment.runner import read_metrics
from experiments.common import RESULTS, comparison, env_dir, write_json


def main(env: str) -> None:
    comparison(env)
    pol = load_policy(env_dir(env) / "dsrl")
    rows = read_metrics(env_dir(env) / "dsrl")
    n = pol.env.state_size
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    omegas = np.zeros((len(seeds), len(episodes), n))
    for r in rows:
        omegas[int(r["seed"]), int(r["episode"])] = [r[f"omega_{i}"] for i in range(n)]
    dims = pol.env.config.shift_dims[:2]
    write_json(RESULTS / f"fig_omega_path_{env}.json",
               {"env": env, "radius": pol.config.rho, "dims": list(dims),
                "omega": omegas.tolist()})
    out = RESULTS / f"fig_omega_path_{env}.png"
    omega_path(omegas, pol.env.disturbance_mean, pol.config.rho,
               f"{env}: learned ω per episode\n(circle = first episode, square = last)", out,
               dims=dims)
    print(f"wrote {out}")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="dubins1")
    main(p.parse_args().env)
