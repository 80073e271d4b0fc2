"""Paper Fig. 3: DSRL returns over learning for the seeds, both Dubins cars."""

from __future__ import annotations

import csv

import numpy as np

from dsrl_jax.experiment.plots import _pyplot
from dsrl_jax.experiment.runner import read_metrics
from experiments.common import RESULTS, comparison, env_dir


def curves(env: str):
    comparison(env)
    rows = read_metrics(env_dir(env) / "dsrl")
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    grid = np.full((len(seeds), len(episodes)), np.nan)
    for r in rows:
        grid[int(r["seed"]), int(r["episode"])] = r["eval_return"]
    return np.asarray(episodes), grid


def main(envs=("dubins1", "dubins2")) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(envs), figsize=(5.2 * len(envs), 3.6), dpi=120)
    with open(RESULTS / "fig_learning_curves.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["env", "seed", "episode", "eval_return"])
        for ax, env in zip(np.atleast_1d(axes), envs, strict=True):
            episodes, grid = curves(env)
            for s, row in enumerate(grid):
                ax.plot(episodes, row, lw=0.7, alpha=0.6, label=f"seed {s}")
                writer.writerows([env, s, int(e), float(v)] for e, v in zip(episodes, row,
                                                                         strict=True))
            ax.plot(episodes, np.nanmean(grid, 0), "k", lw=2, label="mean over seeds")
            ax.fill_between(episodes, np.nanmin(grid, 0), np.nanmax(grid, 0), color="0.5",
                            alpha=0.2, label="min-max over seeds")
            ax.set_xlabel("episode")
            ax.set_ylabel("return of the deterministic policy (reward units)")
            ax.set_title(f"DSRL learning curve: {env}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out = RESULTS / "fig_learning_curves.png"
    fig.savefig(out)
    plt.close(fig)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
