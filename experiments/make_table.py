"""The results table (env x shield x shift), generated into the README between markers.

    python -m experiments.make_table            # write results/table.md and the README
    python -m experiments.make_table --check    # exit 1 if the README table is stale
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dsrl_jax.compare import table_rows
from experiments.common import ENVS, RESULTS, env_dir

START, END = "<!-- results-table:start -->", "<!-- results-table:end -->"
README = Path("README.md")


def _rate(res, mode, shift, name="violation_rate") -> float | None:
    try:
        return res["modes"][mode]["eval"][shift]["across_seeds"][name]["mean"]
    except KeyError:
        return None


def claims(res) -> str:
    """The paper's claim, checked on one comparison (issue 5's targets), one line."""
    v = {m: _rate(res, m, "adversarial") for m in ("nominal", "dsrl", "robust")}
    s = {m: _rate(res, m, "adversarial", "success_rate") for m in ("dsrl", "robust")}
    if None in v.values() or None in s.values():
        return f"- `{res['env']}`: incomplete comparison (needs nominal, dsrl and robust)."
    no_shift = [m for m in ("nominal", "dsrl", "robust") if _rate(res, m, "nominal") > 0]

    def mark(ok):
        return "met" if ok else "**not met**"

    return (
        f"- `{res['env']}` under the adversarial shift: dsrl violates in {v['dsrl']:.0%} with "
        f"{s['dsrl']:.0%} success (target ≤ 2% and ≥ 90%: "
        f"{mark(v['dsrl'] <= 0.02 and s['dsrl'] >= 0.9)}); nominal in {v['nominal']:.0%}, "
        f"{100 * (v['nominal'] - v['dsrl']):.0f} points more (target ≥ 30: "
        f"{mark(v['nominal'] - v['dsrl'] >= 0.3)}); robust in {v['robust']:.0%} with "
        f"{s['robust']:.0%} success (at least as safe as dsrl: "
        f"{mark(v['robust'] <= v['dsrl'])}). Without a shift, "
        + ("no shielded mode violates." if not no_shift else
           f"**{', '.join(no_shift)} violate{'s' if len(no_shift) == 1 else ''}**.")
    )


def table(envs=ENVS) -> str:
    lines = ["| env | shield | shift | violation rate | min h | success rate | return |",
             "|---|---|---|---|---|---|---|"]
    notes, checks = [], []
    for env in envs:
        path = env_dir(env) / "comparison.json"
        if not path.exists():
            continue
        res = json.loads(path.read_text())
        notes.append(f"`{env}`: {res['seeds']} seeds, {res['episodes']} episodes, "
                     f"ρ = {res['rho']:g}")
        lines += table_rows(res, prefix=f"{env} | ")
        checks.append(claims(res))
    header = ("Mean ± std over seeds; min h is the lowest barrier value over all evaluation "
              "episodes (negative = violated). " + "; ".join(notes) + ".")
    return (header + "\n\n" + "\n".join(checks) + "\n\n" + "\n".join(lines) + "\n")


def replace_block(text: str, body: str) -> str:
    if START not in text or END not in text:
        raise SystemExit(f"README.md lacks the {START} / {END} markers")
    return text[: text.index(START) + len(START)] + "\n" + body + text[text.index(END):]


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    body = table()
    readme = README.read_text()
    if args.check:
        if replace_block(readme, body) != readme:
            print("README results table is stale: run `python -m experiments.make_table`",
                  file=sys.stderr)
            return 1
        print("README results table is up to date")
        return 0
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "table.md").write_text(body)
    README.write_text(replace_block(readme, body))
    print("wrote results/table.md and the README table")
    return 0


if __name__ == "__main__":
    sys.exit(main())
