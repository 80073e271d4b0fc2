"""Shared paths, the cached per-env comparison every figure reads, and the
writer that the diagnosis scripts share."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dsrl_jax import configs
from dsrl_jax.experiment import compare

RESULTS = Path("results")
COMMITTED = Path("docs/results")  # what the README cites; results/ is not committed
# The paper's three systems and quad2, the double-integrator quad (beyond the paper).
ENVS = ("dubins1", "dubins2", "quad", "quad2")
# Variants compared on their own (docs/results.md), outside the README table.
VARIANTS = ("quad_gain",)
SEEDS = 5
JOBS = 2  # modes trained at once (dsrl_jax.compare.compare)


def env_dir(env: str) -> Path:
    return RESULTS / env


def comparison(env: str, seeds: int = SEEDS, force: bool = False) -> dict:
    """``results/<env>/comparison.json``, training and evaluating what is missing."""
    cached = None if force else cached_comparison(env, seeds)
    if cached is not None:
        return cached
    return compare.compare(configs.get(env), env_dir(env), seeds=seeds, force=force,
                           progress=True, jobs=JOBS)


def every_mode() -> set[str]:
    """The modes and deployed modes of a complete comparison."""
    return set(compare.MODES) | set(compare.deployed_modes())


def cached_comparison(env: str, seeds: int = SEEDS) -> dict | None:
    """The stored comparison if the current default config and seed count made it."""
    path = env_dir(env) / "comparison.json"
    if not path.exists():
        return None
    cached = json.loads(path.read_text())
    stored = cached.get("config")
    if stored is not None and compare.is_current(stored, configs.get(env)) and \
            cached["seeds"] == seeds and set(cached["modes"]) == every_mode():
        return cached
    print(f"{path} was made with another config, seed count or set of modes: recomputing")
    return None


def write_json(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))
    return path


def write_result(name: str, data) -> Path:
    """``results/<name>.json`` and its committed copy ``docs/results/<name>.json``."""
    write_json(RESULTS / f"{name}.json", data)
    return write_json(COMMITTED / f"{name}.json", data)


def env_argument(doc: str, default: str, argv=None, choices=ENVS,
                 **extra) -> argparse.Namespace:
    """The ``--env`` command line of a diagnosis script (one of ``choices``);
    ``extra`` adds integer options with their defaults (``episodes=32`` gives
    ``--episodes``)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--env", default=default, choices=choices)
    for name, value in extra.items():
        parser.add_argument(f"--{name}", type=int, default=value)
    return parser.parse_args(argv)
