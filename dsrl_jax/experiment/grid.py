"""A hyperparameter grid × seeds trained as one compiled program.

``python -m dsrl_jax sweep --grid rho=0.1,0.2 kappa=0.5,1 --seeds 4`` trains
every point of the product of the listed values on the same seeds at once:
the swept values are the traced leaves of ``hyper.Hyper``, so the grid is a
``jax.vmap`` axis beside the seeds and compiles once. A sweep folder holds

- ``grid.json``: the swept names, their values and each point's folder name;
- ``train/``: the run folder of all points × seeds (its ``--resume`` state);
- ``points/<name>/``: one ordinary run folder per point (its own config, its
  seeds' metrics, policies, summary and learning curve, and ``eval-*.json``),
  which ``evaluate`` and ``load_policy`` read like any run;
- ``sweep.json`` and ``sweep.md``: one row per point (training figures and
  each evaluation shift), and ``sweep.png``: violation and success rate
  against each swept value.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
import time
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from dsrl_jax import evaluate, hyper
from dsrl_jax.configs import Config
from dsrl_jax.experiment import plots, records, runner
from dsrl_jax.experiment.machine import describe
from dsrl_jax.policy import POLICY_FILE, load_policy, save_policy

GRID_FILE = "grid.json"
TRAIN_DIR = "train"
POINTS_DIR = "points"
# Evaluation under these shifts by default: without one, and the two worst cases.
DEFAULT_SHIFTS = ("nominal", "adversarial", "refined")


def parse(pairs: list[str]) -> dict[str, tuple[float, ...]]:
    """``["rho=0.1,0.2", "kappa=1,2"]`` -> ``{"rho": (0.1, 0.2), "kappa": (1.0, 2.0)}``;
    a ``ValueError`` with one line for anything else."""
    if not pairs:
        raise ValueError("--grid needs at least one NAME=V1,V2,... "
                         f"(NAME one of {', '.join(hyper.FIELDS)})")
    grid: dict[str, tuple[float, ...]] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        name = name.strip()
        if not sep:
            raise ValueError(f"grid entry {pair!r} must look like NAME=V1,V2,... "
                             "(e.g. rho=0.1,0.2,0.35)")
        if name not in hyper.FIELDS:
            raise ValueError(f"unknown grid name {name!r}; valid: {', '.join(hyper.FIELDS)}")
        if name in grid:
            raise ValueError(f"grid name {name!r} is given twice")
        values = []
        for item in text.split(","):
            try:
                value = float(item)
            except ValueError:
                raise ValueError(f"grid value {item.strip()!r} of {name} is not a number") from None
            if not math.isfinite(value):
                raise ValueError(f"grid value {item.strip()!r} of {name} is not finite")
            values.append(value)
        if len(set(values)) != len(values):
            raise ValueError(f"grid values of {name} repeat: {text}")
        grid[name] = tuple(values)
    return grid


def _value_for(config: Config, name: str, value: float):
    # A pair-gain env (relative degree 2) takes a swept kappa as (k, k).
    if name == "kappa" and isinstance(config.kappa, tuple):
        return (value,) * len(config.kappa)
    return value


def point_name(index: int, values: dict[str, float]) -> str:
    return f"{index:02d}-" + "-".join(f"{k}{v:g}" for k, v in values.items())


def points(config: Config, grid: dict[str, tuple[float, ...]]) -> list[tuple[dict, Config]]:
    """Every point of the grid (the product, first name slowest) with its
    config; a value the config refuses raises its ``ValueError``."""
    out = []
    for combo in itertools.product(*grid.values()):
        values = dict(zip(grid, combo, strict=True))
        overrides = {hyper.FIELDS[k]: _value_for(config, k, v) for k, v in values.items()}
        try:
            out.append((values, config.override(**overrides)))
        except ValueError as exc:
            shown = ", ".join(f"{k}={v:g}" for k, v in values.items())
            raise ValueError(f"grid point {shown}: {str(exc).splitlines()[0]}") from None
    return out


def run(config: Config, grid: dict[str, tuple[float, ...]] | None, out_dir, seeds: int = 4,
        base_seed: int = 0, resume: bool = False, force: bool = False,
        shifts=DEFAULT_SHIFTS, eval_episodes: int = 32, progress: bool = True,
        log=print, checkpoint_seconds: float = runner.CHECKPOINT_SECONDS) -> dict:
    """Train ``config`` at every grid point × ``seeds`` in one compiled program,
    split the result into one run folder per point, evaluate each under
    ``shifts`` and write the sweep's table and figure. ``resume=True``
    continues ``out_dir`` with its saved grid (``grid`` and ``config`` are then
    read from it). Returns the ``sweep.json`` dict."""
    out_dir = Path(out_dir)
    grid_path = out_dir / GRID_FILE
    if resume:
        if not grid_path.exists():
            raise runner.RunError(f"cannot resume: {out_dir} is not a grid sweep (no {GRID_FILE})")
        saved = runner._read_json(grid_path, ("grid", "seeds", "base_seed"))
        grid = {k: tuple(v) for k, v in saved["grid"].items()}
        seeds, base_seed = saved["seeds"], saved["base_seed"]
        config = runner.read_config(out_dir / TRAIN_DIR)
    elif out_dir.exists() and any(out_dir.iterdir()):
        if not force:
            raise runner.RunError(f"{out_dir} exists; pass --resume to continue it or --force "
                                  "to replace it")
        if not grid_path.exists():
            raise runner.RunError(f"{out_dir} is not a grid sweep (no {GRID_FILE}); --force "
                                  "replaces only a sweep folder")
    grid_points = points(config, grid)
    names = [point_name(i, values) for i, (values, _) in enumerate(grid_points)]
    hypers = hyper.stack([c for _, c in grid_points])
    if not resume:
        if force:  # the sweep's own outputs; train/ is replaced by the runner's --force
            for stale in (POINTS_DIR, "sweep.json", "sweep.md", "sweep.png"):
                path = out_dir / stale
                shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        out_dir.mkdir(parents=True, exist_ok=True)
        grid_path.write_text(json.dumps({"grid": grid, "seeds": seeds, "base_seed": base_seed,
                                         "points": names}, indent=2))
    log(f"{out_dir}: {len(grid_points)} grid points x {seeds} seeds = "
        f"{len(grid_points) * seeds} runs in one program")
    t0 = time.perf_counter()
    flat = runner.run(config, out_dir / TRAIN_DIR, seeds=seeds, base_seed=base_seed,
                      resume=resume, force=force, progress=progress, log=log, hypers=hypers,
                      go_on=f"python -m dsrl_jax sweep --resume {out_dir}",
                      checkpoint_seconds=checkpoint_seconds)
    train_wall = time.perf_counter() - t0
    point_dirs = split(out_dir, grid_points, names, seeds, base_seed, flat)
    t0, evaluations = time.perf_counter(), []
    for i, point_dir in enumerate(point_dirs):
        per_shift, policy = {}, load_policy(point_dir)  # one compile for all its shifts
        for shift in shifts:
            res = evaluate.evaluate_run(point_dir, shift, eval_episodes, policy=policy)
            per_shift[shift] = {"violation_rate": res["across_seeds"]["violation_rate"],
                                "success_rate": res["across_seeds"]["success_rate"],
                                "min_h": res["pooled"]["min_h"]}
        evaluations.append(per_shift)
        if progress:
            log(f"evaluated {i + 1}/{len(point_dirs)}: {point_dir.name}")
    result = {
        "env": config.env, "shield": config.shield,
        "omega_objective": config.omega_objective, "seeds": seeds, "base_seed": base_seed,
        "episodes": config.episodes, "grid": grid, "shifts": list(shifts),
        "eval_episodes": eval_episodes, "machine": describe(),
        "compile_seconds": flat["compile_seconds"], "train_seconds": flat["train_seconds"],
        "train_wall_seconds": train_wall, "eval_seconds": time.perf_counter() - t0,
        "steps_per_s": flat["steps_per_s"],
        "points": [],
    }
    for (values, _), name, point_dir, ev in zip(grid_points, names, point_dirs, evaluations,
                                                strict=True):
        summary = json.loads((point_dir / "summary.json").read_text())
        result["points"].append({
            "name": name, "values": values,
            "train": {k: summary[k]["mean"] for k in ("success_rate", "violation_rate")},
            "train_violating_episodes": sum(summary["whole_run"]["train_violating_episodes"]),
            "omega_final": summary["omega_final"],
            "eval": ev,
        })
    (out_dir / "sweep.json").write_text(json.dumps(result, indent=2))
    (out_dir / "sweep.md").write_text(markdown_table(result) + "\n")
    try:
        plots.sweep_figure(result, out_dir / "sweep.png")
    except Exception as exc:  # plotting must never lose a finished sweep
        log(f"warning: sweep figure not drawn: {exc}")
    return result


def split(out_dir: Path, grid_points, names, seeds: int, base_seed: int, flat: dict):
    """One ordinary run folder per point from the flat run in ``train/``."""
    train_dir = out_dir / TRAIN_DIR
    rows = records.read_metrics(train_dir)
    blob = serialization.msgpack_restore((train_dir / POLICY_FILE).read_bytes())
    dirs = []
    for p, ((_, cfg), name) in enumerate(zip(grid_points, names, strict=True)):
        point_dir = out_dir / POINTS_DIR / name
        if point_dir.exists():
            shutil.rmtree(point_dir)
        point_dir.mkdir(parents=True)
        (point_dir / "config.json").write_text(cfg.to_json())
        (point_dir / "run.json").write_text(json.dumps({"seeds": seeds, "base_seed": base_seed}))
        mine = [{**r, "episode": int(r["episode"]), "seed": int(r["seed"]) - p * seeds}
                for r in rows if p * seeds <= r["seed"] < (p + 1) * seeds]
        records.append_metrics(point_dir, mine)
        part = slice(p * seeds, (p + 1) * seeds)
        save_policy(point_dir, jax.tree.map(lambda x, part=part: np.asarray(x)[part],
                                            blob["actor_params"]),
                    np.asarray(blob["omega"])[part])
        summary = runner.summarise(point_dir, cfg, seeds, flat["compile_seconds"],
                                   flat["train_seconds"])
        summary["grid_point"] = name
        (point_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        try:
            plots.learning_curve(point_dir)
        except Exception:  # noqa: BLE001 - a missing curve must not lose the sweep
            pass
        dirs.append(point_dir)
    return dirs


def markdown_table(result: dict) -> str:
    """One row per point: its values, the training run's own evaluation over
    its final window (``summary.json``), its violating training episodes, and
    each evaluation shift."""
    names = list(result["grid"])
    head = [*names, "final window: success", "final window: violation rate",
            "violating training episodes (all seeds)"]
    for shift in result["shifts"]:
        head += [f"{shift}: violation rate", f"{shift}: success"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for point in result["points"]:
        cells = [f"{point['values'][k]:g}" for k in names]
        cells += [f"{point['train']['success_rate']:.2f}",
                  f"{point['train']['violation_rate']:.3f}",
                  str(point["train_violating_episodes"])]
        for shift in result["shifts"]:
            ev = point["eval"][shift]
            cells += [f"{ev['violation_rate']['mean']:.3f} ± {ev['violation_rate']['std']:.3f}",
                      f"{ev['success_rate']['mean']:.2f} ± {ev['success_rate']['std']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    title = (f"{result['env']}, shield {result['shield']}, {result['seeds']} seeds per point, "
             f"{result['episodes']} episodes; evaluation: {result['eval_episodes']} episodes "
             "per seed and shift, mean ± std over seeds.")
    return title + "\n\n" + "\n".join(lines)
