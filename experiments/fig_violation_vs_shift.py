"""Beyond the paper: violation rate against the size of the worst mean shift (0 to 2 rho)
for every shield mode."""

from __future__ import annotations

import argparse

import numpy as np

from dsrl_jax import evaluate, load_policy
from dsrl_jax.experiment.plots import violation_vs_shift
from dsrl_jax.shield import MODES
from experiments.common import RESULTS, comparison, env_dir, write_json

STEPS = 9


def main(env: str, episodes: int = 16) -> None:
    res = comparison(env)
    rho = res["rho"]
    sizes = np.linspace(0.0, 2.0 * rho, STEPS)
    curves, data = {}, {"env": env, "rho": rho, "sizes": sizes.tolist(), "modes": {}}
    for mode in MODES:
        pol = load_policy(env_dir(env) / mode)
        rates, stds = [], []
        for size in sizes:
            ev = evaluate.evaluate(pol, "adversarial", episodes=episodes, size=float(size))
            rates.append(ev["across_seeds"]["violation_rate"]["mean"])
            stds.append(ev["across_seeds"]["violation_rate"]["std"])
        curves[mode] = (sizes, rates, stds)
        data["modes"][mode] = {"violation_rate": rates, "std_over_seeds": stds}
    write_json(RESULTS / f"fig_violation_vs_shift_{env}.json", data)
    out = RESULTS / f"fig_violation_vs_shift_{env}.png"
    violation_vs_shift(curves, rho, f"{env}: violations vs worst-direction shift "
                       f"({res['seeds']} seeds, mean ± std)", out)
    print(f"wrote {out}")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="dubins1")
    main(p.parse_args().env)
