"""Training speed of each omega objective: ``dsrl`` with the env's default config
through the command line, as a user trains it. Writes a section of
docs/benchmarks.md.

Each row is one fresh ``python -m dsrl_jax train`` process of ``--episodes``
episodes with the persistent compilation cache off; steps/s is the run's
``steps_per_s`` (its last compiled chunk's env steps over that chunk's time) and
compile the run's ``compile_seconds``, both from its summary.json.

Run: .venv/bin/python -m benchmarks.bench_objectives --out docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.report import table, write_section
from dsrl_jax.configs import OMEGA_OBJECTIVES
from dsrl_jax.experiment.machine import describe

START, END = "<!-- bench-objectives:start -->", "<!-- bench-objectives:end -->"


def measure(env: str, objective: str, seeds: int, episodes: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "dsrl_jax", "train", "--env", env, "--shield", "dsrl",
               "--seeds", str(seeds), "--episodes", str(episodes), "--quiet",
               "--set", f"omega_objective={objective}", "--out", str(out)]
        env_vars = {**os.environ, "DSRL_JAX_CACHE": "off"}
        subprocess.run(cmd, check=True, env=env_vars, stdout=subprocess.DEVNULL)
        summary = json.loads((out / "summary.json").read_text())
    return {"env": env, "objective": objective, "steps_per_s": summary["steps_per_s"],
            "compile_s": summary["compile_seconds"]}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="docs/benchmarks.md")
    p.add_argument("--envs", default="dubins1,quad")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=20)
    args = p.parse_args(argv)
    rows = []
    for env in args.envs.split(","):
        for objective in OMEGA_OBJECTIVES:
            r = measure(env, objective, args.seeds, args.episodes)
            print(r, flush=True)
            rows.append(r)
    lines = [
        "## Training speed per ω objective (`make bench-objectives`)",
        "",
        f"Machine: {describe()}. Command: `.venv/bin/python -m benchmarks.bench_objectives "
        f"--out {args.out}`.",
        f"`python -m dsrl_jax train --shield dsrl --set omega_objective=OBJECTIVE` with the "
        f"env's default config, {args.seeds} seeds, {args.episodes} episodes, one fresh "
        "process per row with the compilation cache off. Steps/s: the run's last compiled "
        "chunk (env steps of all seeds, each with one DDPG update, plus the episode's ω "
        "ascent); compile: the run's chunk compile.",
        "",
        *table(["env", "ω objective", "env steps/s (total)", "compile (s)"],
               [[r["env"], r["objective"], f"{r['steps_per_s']:.0f}", f"{r['compile_s']:.1f}"]
                for r in rows], numeric_from=2),
    ]
    write_section(Path(args.out), "\n".join(lines), START, END)


if __name__ == "__main__":
    main()
