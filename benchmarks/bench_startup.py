"""What a user waits for, through the command line as ``make train`` runs it.

Start-up: ``train --env quad`` with the default shield (dsrl), config and seed count
of ``make train``, for one compiled chunk, twice in fresh processes that share one
empty persistent compilation cache folder: the first run traces and compiles, the
second loads the stored chunk (``experiment.chunk_store``) without tracing. Reported:
the chunk's ``compile_seconds`` (trace and compile, or load, from summary.json) and
each process's wall time.

Overhead of the command line: ``train --env dubins1`` at 32 seeds with the reference
2x64 networks for three chunks, the compiled chunks' own rate (trained steps over the
summed chunk times, ``train_seconds``) against the run's wall rate with its checkpoints
and records (``wall_steps_per_s``).

Run: .venv/bin/python -m benchmarks.bench_startup --out docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.report import table, write_section
from dsrl_jax import configs
from dsrl_jax.experiment.machine import describe

START, END = "<!-- bench-startup:start -->", "<!-- bench-startup:end -->"
MAKE_TRAIN_SEEDS = 3  # the Makefile's SEEDS default
REFERENCE_NETS = ["ddpg.actor_hidden=(64,64)", "ddpg.critic_hidden=(64,64)"]


def _train(args: list[str], out: Path, cache: str) -> tuple[dict, float]:
    """One ``train`` process; its summary and wall time."""
    env = {**os.environ, "DSRL_JAX_CACHE": cache}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "dsrl_jax", "train", *args, "--out", str(out),
                    "--quiet"], check=True, env=env, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    return json.loads((out / "summary.json").read_text()), wall


def startup(work: Path, env: str = "quad") -> dict:
    chunk = configs.get(env).chunk_episodes
    args = ["--env", env, "--shield", "dsrl", "--seeds", str(MAKE_TRAIN_SEEDS),
            "--episodes", str(chunk)]
    cache = str(work / "cache")
    cold, cold_wall = _train(args, work / "cold", cache)
    warm, warm_wall = _train(args, work / "warm", cache)
    if warm["return"] != cold["return"] or warm.get("chunks_loaded") != 1:
        raise RuntimeError("the second run did not load the first run's chunk, or its "
                           "numbers differ")
    return {"env": env, "episodes": chunk, "seeds": MAKE_TRAIN_SEEDS,
            "cold_compile_s": cold["compile_seconds"], "cold_wall_s": cold_wall,
            "warm_compile_s": warm["compile_seconds"], "warm_wall_s": warm_wall}


def cli_overhead(work: Path, env: str = "dubins1", seeds: int = 32) -> dict:
    episodes = 3 * configs.get(env).chunk_episodes
    summary, _ = _train(["--env", env, "--shield", "dsrl", "--seeds", str(seeds),
                         "--episodes", str(episodes), "--set", *REFERENCE_NETS],
                        work / "overhead", "off")
    horizon = configs.get(env).env_config.horizon
    return {"env": env, "seeds": seeds, "episodes": episodes,
            "chunk_steps_per_s": seeds * episodes * horizon / summary["train_seconds"],
            "wall_steps_per_s": summary["wall_steps_per_s"]}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="docs/benchmarks.md")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as work:
        s = startup(Path(work))
        o = cli_overhead(Path(work))
    print(s, o, flush=True)
    ratio = o["wall_steps_per_s"] / o["chunk_steps_per_s"]
    lines = [
        "## Start-up and the command line's overhead (`make bench-startup`)",
        "",
        f"Machine: {describe()}. Command: `.venv/bin/python -m benchmarks.bench_startup "
        f"--out {args.out}`.",
        f"`make train ENV={s['env']}` (dsrl, its default config, {s['seeds']} seeds) for one "
        f"chunk of {s['episodes']} episodes, twice, each a fresh process, both with one "
        "persistent compilation cache folder that is empty before the first. Compile: the "
        "chunk's trace and compile (first run) or the load of the stored chunk "
        "(`experiment.chunk_store`, second run), from summary.json; wall: the whole "
        "process, imports, evaluation and records included.",
        "",
        *table(["run", "compile (s)", "wall (s)"],
               [["first (empty cache)", f"{s['cold_compile_s']:.1f}", f"{s['cold_wall_s']:.1f}"],
                ["second (same config)", f"{s['warm_compile_s']:.1f}",
                 f"{s['warm_wall_s']:.1f}"]]),
        "",
        f"`train --env {o['env']}` (dsrl) at {o['seeds']} seeds with the reference 2x64 "
        f"networks, {o['episodes']} episodes, cache off: the compiled chunks run at "
        f"{o['chunk_steps_per_s']:.0f} env steps/s, the whole run with its checkpoints and "
        f"records at {o['wall_steps_per_s']:.0f} ({ratio:.0%} of the chunks' rate).",
    ]
    write_section(Path(args.out), "\n".join(lines), START, END)
    return s, o


if __name__ == "__main__":
    main()
