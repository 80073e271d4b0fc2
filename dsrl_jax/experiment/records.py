"""A run's per-episode record, ``metrics.csv``: one row per episode and seed."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

METRIC_COLUMNS = ("return", "min_h", "violations", "success", "eval_return", "eval_min_h",
                  "eval_violation_rate", "eval_success_rate", "omega_dist", "omega_loss",
                  "intervention", "infeasible", "critic_loss", "actor_loss")


def metric_rows(metrics, first_episode: int, steps_per_s: float):
    m = {k: np.asarray(v) for k, v in metrics.items()}
    seeds, episodes = m["return"].shape
    for e in range(episodes):
        for s in range(seeds):
            row = {"episode": first_episode + e, "seed": s}
            row.update({c: float(m[c][s, e]) for c in METRIC_COLUMNS})
            row.update({f"omega_{i}": float(v) for i, v in enumerate(m["omega"][s, e])})
            row["steps_per_s"] = steps_per_s
            yield row


def read_metrics(run_dir) -> list[dict[str, float]]:
    with open(Path(run_dir) / "metrics.csv") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def append_metrics(run_dir: Path, rows) -> None:
    rows = list(rows)
    path = run_dir / "metrics.csv"
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        if new:
            writer.writeheader()
        writer.writerows(rows)


def truncate_metrics(run_dir: Path, episodes_done: int) -> None:
    """Drop rows past the checkpoint (written by a chunk that was not saved)
    and a last line cut short by a crash; rewritten atomically, so an
    interrupt here leaves the old file, not an empty one."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        fields, rows = reader.fieldnames or [], list(reader)

    def whole(row) -> bool:
        return None not in row and all(row.get(f) not in (None, "") for f in fields)

    keep = [r for r in rows if whole(r) and int(float(r["episode"])) < episodes_done]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(keep)
    os.replace(tmp, path)


def metrics_problem(run_dir: Path, required: bool) -> str | None:
    """Why ``metrics.csv`` cannot be resumed from (None when it can): missing
    (when ``required``), not text, empty, or without this record's columns."""
    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return f"{path} is missing" if required else None
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), None)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        return f"{path}: not a readable CSV file ({type(exc).__name__})"
    needed = ("episode", "seed", *METRIC_COLUMNS)
    if header is None or any(c not in header for c in needed):
        return f"{path}: not this run's metrics (its header lacks the metric columns)"
    return None
