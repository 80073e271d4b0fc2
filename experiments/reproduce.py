"""`make reproduce`: every figure and the table, from scratch or from cached results.

Trains and evaluates every shield mode per env (``results/<env>/``), draws the figures
into ``results/``, regenerates the README table, checks it, and records the time taken.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from dsrl_jax import configs
from dsrl_jax.experiment import compare, interrupts
from dsrl_jax.experiment.machine import describe
from experiments import (
    fig_learning_curves,
    fig_omega_path,
    fig_targets,
    fig_trajectories,
    fig_violation_vs_shift,
    make_table,
)
from experiments.common import (
    ENVS,
    JOBS,
    RESULTS,
    SEEDS,
    cached_comparison,
    comparison,
    env_dir,
    write_json,
)

FIGURES = Path("docs/figures")


_MODE_COST = {"none": 0.6, "nominal": 1.0, "dsrl": 1.3, "robust": 1.2}


def _cost(run: compare.PendingRun) -> float:
    """Rough training cost of one pending run, for longest-first scheduling."""
    config = run.config
    if config is None:  # a resumed run: unknown remainder, start it early
        return float("inf")
    width = sum(config.ddpg.critic_hidden) + sum(config.ddpg.actor_hidden)
    return config.episodes * config.env_config.horizon * width * _MODE_COST[config.shield]


def train_everything(envs, force: bool) -> None:
    """Every (env, mode) run that is missing, in one pool of JOBS processes,
    longest first, so no worker idles while another env's slow mode runs."""
    pending = []
    for env in envs:
        if force:  # recomputed below from the retrained runs, not reused
            (env_dir(env) / "comparison.json").unlink(missing_ok=True)
        pending += compare.pending_trainings(configs.get(env), env_dir(env), seeds=SEEDS,
                                             force=force)
    compare.train_all(sorted(pending, key=_cost, reverse=True), jobs=JOBS)


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--envs", default=",".join(ENVS))
    p.add_argument("--force", action="store_true", help="retrain even if results exist")
    args = p.parse_args(argv)
    envs = tuple(args.envs.split(","))
    # An env whose runs are current but whose comparison is not (one that lacks a
    # deployed mode, say) is evaluated again, not retrained.
    trained = [e for e in envs if args.force or (cached_comparison(e) is None and
               compare.pending_trainings(configs.get(e), env_dir(e), seeds=SEEDS,
                                         log=lambda _: None))]
    steps = [("train all modes", lambda: train_everything(trained, args.force))]
    steps += [(f"compare {e}", lambda e=e: comparison(e, force=False)) for e in envs]
    steps += [(f"trajectories {e}", lambda e=e: fig_trajectories.main(e))
              for e in envs if e != "quad2"]
    steps += [("learning curves", lambda: fig_learning_curves.main(
        tuple(e for e in ("dubins1", "dubins2") if e in envs)))]
    steps += [(f"violation vs shift {e}", lambda e=e: fig_violation_vs_shift.main(e))
              for e in envs]
    steps += [("omega path", lambda: fig_omega_path.main(envs[0]))]
    steps += [("targets figure", fig_targets.main)]
    started, t0, timings = time.time(), time.perf_counter(), {}
    for i, (name, fn) in enumerate(steps, 1):
        print(f"[{i}/{len(steps)}] {name} (elapsed {time.perf_counter() - t0:.0f} s)",
              flush=True)
        t = time.perf_counter()
        rc = fn()
        timings[name] = time.perf_counter() - t
        if isinstance(rc, int) and rc != 0:
            return rc
    total = time.perf_counter() - t0
    write_json(RESULTS / "reproduce_time.json", {
        "seconds": total, "steps": timings, "envs": list(envs), "trained": trained,
        "machine": describe()})
    # The README shows the figures from docs/figures/ (results/ is not committed);
    # only those this run drew, not leftovers of earlier runs.
    FIGURES.mkdir(parents=True, exist_ok=True)
    for png in sorted(RESULTS.glob("*.png")):
        if png.stat().st_mtime >= started:
            shutil.copy2(png, FIGURES / png.name)
    print(f"copied the figures to {FIGURES}/")
    # Last, so the README can state how long this run took.
    rc = make_table.main([])
    print(f"done in {total:.0f} s")
    return rc


if __name__ == "__main__":
    interrupts.interrupt_on_sigterm()  # kill PID stops the workers too, as Ctrl-C does
    try:
        code = main()
    except KeyboardInterrupt as exc:
        print("interrupted: finished runs and checkpoints are kept; run it again to continue")
        code = interrupts.exit_code(exc)
    raise SystemExit(code)
