"""Figures drawn from run folders (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curve(run_dir, out=None) -> Path:
    """Mean and min-max spread over seeds of the evaluation and training returns."""
    from dsrl_jax.runner import read_metrics

    run_dir = Path(run_dir)
    rows = read_metrics(run_dir)
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for col, label, color in (("eval_return", "deterministic policy", "C0"),
                              ("return", "exploring policy", "C1")):
        grid = np.full((len(seeds), len(episodes)), np.nan)
        for r in rows:
            grid[int(r["seed"]), int(r["episode"])] = r[col]
        mean = np.nanmean(grid, axis=0)
        ax.plot(episodes, mean, color=color, label=f"{label} (mean of {len(seeds)} seeds)")
        ax.fill_between(episodes, np.nanmin(grid, 0), np.nanmax(grid, 0), color=color,
                        alpha=0.2, label=f"{label} (min-max over seeds)")
    ax.set_xlabel("episode")
    ax.set_ylabel("episode return (reward units)")
    ax.set_title(f"Learning curve: {run_dir.name}")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out) if out else run_dir / "learning_curve.png"
    fig.savefig(out)
    plt.close(fig)
    return out
