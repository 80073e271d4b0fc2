"""The table of the omega-objective records in docs/results/omega-objectives/.

Each record folder (``<env>-<objective>``) holds one run's config, summary and
``eval-<shift>.json`` (made by ``train`` and ``evaluate --shift all``); this
script writes their violation and success rates into the folder's README
between markers, or with ``--check`` exits 1 when the README's block is stale.

Run: .venv/bin/python -m experiments.objective_records [--check]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

FOLDER = Path("docs/results/omega-objectives")
START, END = "<!-- records:start -->", "<!-- records:end -->"
SHIFTS = ("nominal", "adversarial", "refined")


def _cell(path: Path) -> str:
    if not path.exists():
        return "–"
    pooled = json.loads(path.read_text())["pooled"]
    return f"{pooled['violation_rate']:.1%} / {pooled['success_rate']:.0%}"


def _foc(path: Path) -> str:
    """The largest angle over seeds between the objective's gradient at the
    learned omega and omega - c (experiments/diagnose_objective.py)."""
    if not path.exists():
        return "–"
    return f"{max(r['foc_angle_deg'] for r in json.loads(path.read_text())['seeds']):.1f}°"


def table(folder: Path = FOLDER) -> str:
    lines = ["| record | training episodes violating | " + " | ".join(
        f"{s}: violations / success" for s in SHIFTS)
        + " | first-order condition, worst seed | trained on |",
             "|---" * (len(SHIFTS) + 4) + "|"]
    for record in sorted(p for p in folder.iterdir() if (p / "summary.json").exists()):
        summary = json.loads((record / "summary.json").read_text())
        violating = sum(summary["whole_run"]["train_violating_episodes"])
        share = violating / (summary["episodes"] * summary["seeds"])
        cells = [_cell(record / f"eval-{s}.json") for s in SHIFTS]
        lines.append(f"| {record.name} | {share:.1%} | " + " | ".join(cells)
                     + f" | {_foc(record / 'diagnose_objective.json')} | {summary['machine']} |")
    return ("Pooled over the seeds' evaluation episodes (32 per seed and shift). The "
            "first-order condition is the largest angle over seeds between the objective's "
            "gradient at the learned omega and omega - c (0 at a maximiser on the ball's "
            "boundary; `experiments/diagnose_objective.py`).\n\n"
            + "\n".join(lines) + "\n")


def fill(text: str, body: str) -> str:
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{body}{END}{tail}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    readme = FOLDER / "README.md"
    text = readme.read_text()
    if START not in text or END not in text:
        print(f"error: {readme} has no {START} ... {END} block", file=sys.stderr)
        return 2
    new = fill(text, table())
    if args.check:
        if new != text:
            print(f"stale records table in {readme}: run python -m experiments."
                  "objective_records", file=sys.stderr)
            return 1
        return 0
    readme.write_text(new)
    print(f"wrote {readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
