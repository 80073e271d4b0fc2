"""Every shielded mode of every comparison against the targets: violations under the
headline adversary against success under it, the targets' corner shaded (the success
floor is 90%, or robust's + 30 points on the envs judged relative to robust). The
other targets (the worst seed, no shift) are in docs/results.md's targets table.

Run: .venv/bin/python -m experiments.fig_targets
Reads the comparisons as ``make_table`` does; writes results/fig_targets.png and .json.
"""

from __future__ import annotations

from dsrl_jax.experiment import compare
from dsrl_jax.experiment.plots import targets_figure
from experiments import make_table
from experiments.common import RESULTS, write_json


def panel(res: dict) -> dict | None:
    """One env's points and its targets' corner (None without a headline adversary or,
    on an env judged relative to robust, without robust's figures)."""
    shift = make_table.headline_shift(res)
    if shift is None:
        return None
    floor = make_table.success_floor(res, "success", shift)
    if floor is None:
        return None
    points = []
    for mode, entry in res["modes"].items():
        fig = None if mode == "none" else make_table.mode_figures(res, mode, shift)
        if fig is not None:
            points.append({"mode": mode, "success": fig["success"],
                           "violation": fig["violation"],
                           "deployed": compare.is_deployed(entry)})
    return {"env": res["env"], "adversary": make_table.ADVERSARY[shift],
            "success_floor": floor[0], "violation_ceiling": make_table.POOLED_MAX_VIOLATION,
            "points": points}


def main() -> None:
    panels = [p for p in map(panel, make_table.comparisons()) if p is not None]
    write_json(RESULTS / "fig_targets.json", panels)
    out = targets_figure(panels, RESULTS / "fig_targets.png")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
