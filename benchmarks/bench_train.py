"""Training-engine throughput: env steps/s (with one DDPG update per step,
the actor's gradient through the QP) at several seed counts, and the compile
time of the episode chunk. Writes a section of docs/benchmarks.md.

Run: .venv/bin/python -m benchmarks.bench_train --out docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.report import table, write_section
from dsrl_jax import configs, train
from dsrl_jax.envs.dubins import THREE_DISCS  # the multi-row case: the dubins1_discs env
from dsrl_jax.experiment.machine import describe
from dsrl_jax.experiment.runner import seed_keys

START, END = "<!-- bench-train:start -->", "<!-- bench-train:end -->"


# Timed chunks per row, median taken: one chunk of a few tenths of a second
# varies by tens of percent on a shared CPU.
REPEATS = 3


def measure(env: str, shield: str, seeds: int, episodes: int = 2, obstacles=None) -> dict:
    # The reference size of the comparison: 2x64 MLPs, batch 128.
    extra = {"env.obstacles": obstacles} if obstacles else {}
    cfg = configs.get(env).override(shield=shield, warmup_steps=128, episodes=episodes,
                                    **{"ddpg.actor_hidden": (64, 64),
                                       "ddpg.critic_hidden": (64, 64),
                                       "ddpg.batch_size": 128}, **extra)
    fns = train.make_train_fns(cfg)
    state = jax.jit(jax.vmap(fns.init))(seed_keys(0, seeds))
    chunk = jax.jit(jax.vmap(fns.run_chunk, in_axes=(0, None, None)), static_argnums=2)
    t = time.perf_counter()
    compiled = chunk.lower(state, jnp.int32(0), episodes).compile()
    compile_s = time.perf_counter() - t
    state, m = compiled(state, jnp.int32(0))  # warm: past the warm-up, buffers filled
    jax.block_until_ready(m)
    runs = []
    for i in range(1, REPEATS + 1):
        t = time.perf_counter()
        state, m = compiled(state, jnp.int32(i * episodes))
        jax.block_until_ready(m)
        runs.append(time.perf_counter() - t)
    run_s = statistics.median(runs)
    steps = seeds * episodes * fns.env.horizon
    return {"env": env, "shield": shield, "seeds": seeds, "steps_per_s": steps / run_s,
            "compile_s": compile_s, "rows": len(fns.env.relative_degrees)}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="docs/benchmarks.md")
    p.add_argument("--seeds", default="1,8,32,64")
    p.add_argument("--env", default="dubins1")
    p.add_argument("--shields", default="nominal,dsrl")
    p.add_argument("--three-discs", default="1,8,32,64",
                   help="seed counts to also time with THREE_DISCS (dubins envs; '' for none)")
    args = p.parse_args(argv)
    rows = []
    three = [int(s) for s in args.three_discs.split(",") if s]
    for shield in args.shields.split(","):
        for obstacles, counts in ((None, args.seeds.split(",")), (THREE_DISCS, three)):
            for seeds in (int(s) for s in counts):
                r = measure(args.env, shield, seeds, obstacles=obstacles)
                print(r, flush=True)
                rows.append(r)
    lines = [
        "## Training engine (`make bench-train`)",
        "",
        f"Machine: {describe()}. Command: `.venv/bin/python -m benchmarks.bench_train "
        f"--out {args.out}`.",
        f"Env `{args.env}`, horizon 200, DDPG 2x64 MLPs, batch 128, one update per env step "
        "with the actor's gradient through the QP shield; `dsrl` adds the end-of-episode "
        "omega ascent (a `jax.grad` through a shielded rollout). Steps/s are the total over "
        f"all seeds of a jitted chunk of 2 episodes after warm-up, the median of {REPEATS} "
        "consecutive chunks; compile time is "
        "`lower().compile()` of that chunk. Rows 3: the same env with the discs "
        f"{THREE_DISCS} (`dsrl_jax.envs.dubins.THREE_DISCS`, the `dubins1_discs` env), "
        "a three-row QP.",
        "",
        *table(["shield", "rows", "seeds", "env steps/s (total)", "steps/s per seed",
                "compile (s)"],
               [[r["shield"], str(r["rows"]), str(r["seeds"]), f"{r['steps_per_s']:.0f}",
                 f"{r['steps_per_s'] / r['seeds']:.0f}", f"{r['compile_s']:.1f}"]
                for r in rows]),
    ]
    write_section(Path(args.out), "\n".join(lines), START, END)


if __name__ == "__main__":
    main()
