"""Train every mode on the same seeds and evaluate all under every shift.

A comparison's mode (``MODES``) is one run folder and one table row: a shield
mode of ``shield.MODES``, with ``dsrl`` split by the omega objective it learns
by (``dsrl`` is the paper's ``return``; ``dsrl-slack`` and ``dsrl-critic``
the others of ``configs.OMEGA_OBJECTIVES``).

A deployed mode (``deployed_modes``, ``<mode>+robust``) is one more row without a
run folder of its own: a trained mode's actors evaluated behind the robust
shield (``LoadedPolicy.with_shield``). The shield a policy trains behind and the
one it is deployed behind need not be the same: for a disturbance that adds to
the dynamics, the robust shield is the exact per-state worst case over the
ball, while the learned omega of ``dsrl`` shapes what the policy learns.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import NamedTuple

from dsrl_jax import evaluate, shield
from dsrl_jax.configs import OMEGA_OBJECTIVES, Config
from dsrl_jax.experiment import chunk_store, interrupts, runner
from dsrl_jax.experiment.machine import describe
from dsrl_jax.policy import load_policy


def _modes() -> dict[str, dict]:
    """Mode name -> the config fields it sets. Shields that do not learn omega
    keep the default objective, which they never read."""
    out = {}
    for mode in shield.MODES:
        if mode != "dsrl":
            out[mode] = {"shield": mode, "omega_objective": "return"}
            continue
        for objective in OMEGA_OBJECTIVES:
            name = "dsrl" if objective == "return" else f"dsrl-{objective}"
            out[name] = {"shield": "dsrl", "omega_objective": objective}
    return out


MODES = _modes()

# The shield a deployed mode puts a trained policy behind.
DEPLOY_SHIELD = "robust"


def deployed_modes(modes=tuple(MODES)) -> dict[str, str]:
    """``<mode>+robust`` -> ``mode`` for every trained mode of ``modes`` that a
    comparison also evaluates behind the robust shield: the shielded ones other
    than robust itself."""
    return {f"{mode}+{DEPLOY_SHIELD}": mode for mode in modes
            if MODES[mode]["shield"] not in ("none", DEPLOY_SHIELD)}


def is_deployed(entry: dict) -> bool:
    """Whether a comparison's mode entry is a deployed mode (it trained nothing)."""
    return "deployed" in entry


class PendingRun(NamedTuple):
    """One mode's training still to do (``config`` is None when resuming)."""

    config: Config | None
    run_dir: Path
    seeds: int
    resume: bool
    force: bool


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _train_mode(run: PendingRun, progress: bool) -> str:
    runner.run(run.config, run.run_dir, seeds=run.seeds, resume=run.resume, force=run.force,
               progress=progress)
    return str(run.run_dir)


def mode_config(config: Config, mode: str) -> Config:
    """``config`` as the comparison trains ``mode`` (a key of ``MODES``)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; valid: {', '.join(MODES)}")
    return config.override(**MODES[mode])


def pending_trainings(config: Config, out_dir, seeds: int = 5, modes=tuple(MODES),
                      force: bool = False, log=print) -> list[PendingRun]:
    """Every mode in ``out_dir`` that needs training (missing, unfinished or stale)."""
    out_dir = Path(out_dir)
    pending = []
    for mode in modes:
        run_dir = out_dir / mode
        run_config = mode_config(config, mode)
        saved = run_dir / "config.json"
        stale = saved.exists() and not (is_current(_read_json(saved), run_config)
                                        and _seeds_of(run_dir) == seeds)
        if stale:
            log(f"[{mode}] {run_dir} was trained with another config or seed count: retraining")
        if force or stale or not (run_dir / "summary.json").exists():
            resume = not (force or stale) and runner.recover_checkpoint(run_dir)
            log(f"[{mode}] training {seeds} seeds x {config.episodes} episodes -> {run_dir}")
            pending.append(PendingRun(None if resume else run_config, run_dir, seeds, resume,
                                      force or stale))
    return pending


def _start_worker(parent: int, store_chunks: bool) -> None:
    """A training worker: it stops with its parent, and stores its compiled
    chunks when the parent does (the XLA cache's folder reaches it through the
    environment)."""
    interrupts.stop_with_parent(parent)
    if store_chunks:
        chunk_store.enable()


def train_all(pending: list[PendingRun], jobs: int = 1, progress: bool = True,
              log=print, train_fn=_train_mode) -> None:
    """Run ``pending_trainings`` output, ``jobs`` at a time in spawned processes.

    ``train_fn(run, progress)`` trains one entry (a module-level function, so
    spawned workers can import it). Ctrl-C or a SIGTERM (with
    ``interrupts.interrupt_on_sigterm``) stops every worker through the
    runner's interrupt path; a worker whose parent dies stops too.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if jobs == 1 or len(pending) <= 1:
        for run in pending:
            train_fn(run, progress)
        return
    # spawn, not fork: a forked JAX runtime can deadlock.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_start_worker,
                             initargs=(os.getpid(), chunk_store.is_enabled())) as pool:
        try:
            futures = [pool.submit(interrupts.run_task, train_fn, run, False)
                       for run in pending]
            for future in as_completed(futures):
                log(f"trained {future.result()}")
        except KeyboardInterrupt:
            # Ctrl-C reaches the whole process group, a SIGTERM this process
            # only: pass it on either way (a worker takes one interrupt), and
            # withdraw the queued runs, so the workers checkpoint and stop.
            interrupts.interrupt_children()
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def compare(config: Config, out_dir, seeds: int = 5, modes=tuple(MODES),
            episodes_eval: int = 32, force: bool = False, progress: bool = True, log=print,
            jobs: int = 1) -> dict:
    """One run folder per mode (keys of ``MODES``) in ``out_dir``; writes
    comparison.json and .md, with a row for every mode and deployed mode
    (``deployed_modes``). A deployed mode's ``train`` is its trained mode's
    summary, and its ``deployed`` names that mode and the shield.

    A mode whose folder already holds a finished run (summary.json) of the
    same config is not retrained unless ``force``, so an interrupted comparison
    continues; a folder trained with another config is retrained.

    ``jobs > 1`` trains that many modes at once in separate processes. One
    XLA process keeps only about 1.2 of this machine's 2 cores busy at these
    network sizes, so two jobs finish sooner; every mode's numbers are the
    same as when trained alone (each run is deterministic on its own).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {"env": config.env, "seeds": seeds, "episodes": config.episodes,
               "rho": config.env_config.shift_size, "config": same_form(config),
               "machine": describe(), "modes": {}}
    train_all(pending_trainings(config, out_dir, seeds, modes, force, log), jobs, progress, log)
    summaries, policies = {}, {}
    for mode in modes:
        run_dir = out_dir / mode
        summaries[mode] = json.loads((run_dir / "summary.json").read_text())
        evals, policies[mode] = {}, load_policy(run_dir)
        for shift in evaluate.SHIFTS:
            log(f"[{mode}] evaluating under {shift} shift")
            evals[shift] = evaluate.evaluate_run(run_dir, shift, episodes_eval, policies[mode])
        results["modes"][mode] = {"train": summaries[mode], "eval": evals}
    for name, trained in deployed_modes(modes).items():
        evals = {}
        for shift in evaluate.SHIFTS:
            log(f"[{name}] evaluating {trained}'s policy behind the {DEPLOY_SHIELD} shield "
                f"under {shift} shift")
            evals[shift] = evaluate.evaluate_run(out_dir / trained, shift, episodes_eval,
                                                 policies[trained], shield=DEPLOY_SHIELD)
        results["modes"][name] = {"train": summaries[trained], "eval": evals,
                                  "deployed": {"trained_as": trained, "shield": DEPLOY_SHIELD}}
    (out_dir / "comparison.json").write_text(json.dumps(results, indent=2))
    (out_dir / "comparison.md").write_text(markdown_table(results))
    return results


def same_form(config: Config) -> dict:
    """The config as its JSON file reads back (tuples as lists), for comparisons."""
    return json.loads(config.to_json())


def saved_form(saved: dict) -> dict | None:
    """A stored config dict rebuilt through ``Config`` (None if it does not load:
    another schema version, or a field that is missing or unknown)."""
    try:
        return same_form(Config.from_dict(saved))
    except (KeyError, TypeError, ValueError):
        return None


def is_current(saved: dict, config: Config) -> bool:
    """Whether a stored config dict is ``config``."""
    return saved_form(saved) == same_form(config)


def _seeds_of(run_dir: Path) -> int | None:
    try:
        return int(json.loads((run_dir / "run.json").read_text())["seeds"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def table_rows(results: dict, prefix: str = "") -> list[str]:
    """One Markdown row per (mode, shift): violation rate, min h, success, return."""
    rows = []
    for mode, res in results["modes"].items():
        for shift, ev in res["eval"].items():
            a = ev["across_seeds"]
            rows.append(
                f"| {prefix}{mode} | {shift} | {a['violation_rate']['mean']:.2f} ± "
                f"{a['violation_rate']['std']:.2f} | {ev['pooled']['min_h']:.3f} | "
                f"{a['success_rate']['mean']:.2f} ± {a['success_rate']['std']:.2f} | "
                f"{a['mean_return']['mean']:.1f} ± {a['mean_return']['std']:.1f} |")
    return rows


def markdown_table(results: dict) -> str:
    """mode x shift table: violation rate, min h, success rate, return (seed spread)."""
    lines = [f"Env `{results['env']}`, {results['seeds']} seeds, shift size rho = "
             f"{results['rho']:g} (beyond: 2 rho). Mean ± std over seeds.", "",
             "| shield | shift | violation rate | min h | success rate | return |",
             "|---|---|---|---|---|---|", *table_rows(results)]
    return "\n".join(lines) + "\n"
