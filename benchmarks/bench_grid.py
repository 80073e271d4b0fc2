"""A hyperparameter grid in one program against the same runs one after
another, both through the command line as users run them: the default
``dubins1`` dsrl config, 12 points (rho x kappa) x 4 seeds, a short training
(``--episodes``), the persistent compilation cache off. Writes a section of
docs/benchmarks.md.

Run: .venv/bin/python -m benchmarks.bench_grid --out docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.report import table, write_section
from dsrl_jax.experiment.machine import describe

START, END = "<!-- bench-grid:start -->", "<!-- bench-grid:end -->"
RHO, KAPPA = (0.1, 0.2, 0.35, 0.5), (0.5, 1.0, 2.0)


def _cli(args: list[str]) -> float:
    env = {**os.environ, "DSRL_JAX_CACHE": "off"}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "dsrl_jax", *args, "--quiet"], check=True, env=env,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def measure(env: str, shield: str, seeds: int, episodes: int, work: Path) -> dict:
    common = ["--env", env, "--shield", shield, "--seeds", str(seeds), "--episodes",
              str(episodes)]
    grid_text = [f"rho={','.join(map(str, RHO))}", f"kappa={','.join(map(str, KAPPA))}"]
    grid_wall = _cli(["sweep", *common, "--grid", *grid_text, "--shifts", "nominal",
                      "--eval-episodes", "1", "--out", str(work / "grid")])
    sweep = json.loads((work / "grid" / "sweep.json").read_text())
    sequential_wall, compiles, rates = 0.0, [], []
    for i, (rho, kappa) in enumerate(itertools.product(RHO, KAPPA)):
        out = work / f"point-{i:02d}"
        sequential_wall += _cli(["train", *common, "--set", f"env.rho={rho}",
                                 f"env.kappa={kappa}", "--out", str(out)])
        summary = json.loads((out / "summary.json").read_text())
        compiles.append(summary["compile_seconds"])
        rates.append(summary["steps_per_s"])
    grid_train_wall = grid_wall - sweep["eval_seconds"]
    return {"points": len(RHO) * len(KAPPA), "seeds": seeds, "episodes": episodes,
            "grid_wall_s": grid_train_wall, "grid_compile_s": sweep["compile_seconds"],
            "grid_steps_per_s": sweep["steps_per_s"], "sequential_wall_s": sequential_wall,
            "single_compile_s": compiles[0], "single_compile_mean_s": sum(compiles) / len(compiles),
            "single_steps_per_s": sum(rates) / len(rates)}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="docs/benchmarks.md")
    p.add_argument("--env", default="dubins1")
    p.add_argument("--shield", default="dsrl")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--episodes", type=int, default=10)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as work:
        r = measure(args.env, args.shield, args.seeds, args.episodes, Path(work))
    print(r, flush=True)
    lines = [
        "## A grid in one program (`make bench-grid`)",
        "",
        f"Machine: {describe()}. Command: `.venv/bin/python -m benchmarks.bench_grid "
        f"--out {args.out}`.",
        f"The default `{args.env}` `{args.shield}` config, {args.episodes} episodes, "
        f"{r['points']} points (rho in {RHO} x kappa in {KAPPA}) x {args.seeds} seeds, "
        "through the command line with the compilation cache off: one `sweep --grid` "
        "(its wall time less its evaluation) against the 12 `train` runs one after another "
        "(the sum of their wall times, each a fresh process).",
        "",
        *table(["", "wall time (s)", "compile (s)", "env steps/s"],
               [[f"one `sweep --grid`, {r['points'] * args.seeds} runs",
                 f"{r['grid_wall_s']:.0f}", f"{r['grid_compile_s']:.1f}",
                 f"{r['grid_steps_per_s']:.0f}"],
                [f"{r['points']} `train` runs of {args.seeds} seeds",
                 f"{r['sequential_wall_s']:.0f}", f"{r['single_compile_mean_s']:.1f} each",
                 f"{r['single_steps_per_s']:.0f}"]], numeric_from=None),
        "",
        f"The grid takes {r['sequential_wall_s'] / r['grid_wall_s']:.1f}x less wall time; its "
        f"compile is {r['grid_compile_s'] / r['single_compile_s']:.2f}x one run's. Per env "
        f"step the grid trains at {r['grid_steps_per_s'] / r['single_steps_per_s']:.2f}x the "
        "single runs' rate (steps/s of each run's last chunk), so over a longer training the "
        "gain tends to what the grid saves up front: the other runs' compiles and process "
        "starts.",
    ]
    write_section(Path(args.out), "\n".join(lines), START, END)
    return r


if __name__ == "__main__":
    main()
