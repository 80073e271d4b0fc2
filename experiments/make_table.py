"""The results table (env x shield x shift), generated into the README between markers.

    python -m experiments.make_table            # write results/table.md and the README
    python -m experiments.make_table --check    # exit 1 if the README table is stale

``make reproduce`` also copies each comparison to ``docs/results/<env>.json`` (committed),
so a test can check the README against them without rerunning anything.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from dsrl_jax.compare import table_rows
from experiments.common import COMMITTED, ENVS, RESULTS, env_dir

START, END = "<!-- results-table:start -->", "<!-- results-table:end -->"
# The last reproduce's wall time: a measurement of one run, not derived from the
# comparisons, so it lives outside the checked table block.
TIME_START, TIME_END = "<!-- reproduce-time:start -->", "<!-- reproduce-time:end -->"
README = Path("README.md")


def _rate(res, mode, shift, name="violation_rate") -> float | None:
    """A mean over seeds, rounded to the two decimals the table shows (so the
    targets are judged on the printed numbers)."""
    try:
        return round(res["modes"][mode]["eval"][shift]["across_seeds"][name]["mean"], 2)
    except KeyError:
        return None


def claims(res) -> str:
    """The paper's claim, checked on one comparison (issue 5's targets), one line."""
    v = {m: _rate(res, m, "adversarial") for m in ("nominal", "dsrl", "robust")}
    s = {m: _rate(res, m, "adversarial", "success_rate") for m in ("dsrl", "robust")}
    n = {m: _rate(res, m, "nominal") for m in ("nominal", "dsrl", "robust")}
    if None in v.values() or None in s.values() or None in n.values():
        return (f"- `{res['env']}`: incomplete comparison (needs nominal, dsrl and robust "
                "under the nominal and adversarial shifts).")
    no_shift = [m for m, rate in n.items() if rate > 0]

    def mark(ok):
        return "met" if ok else "**not met**"

    return (
        f"- `{res['env']}` under the adversarial shift: dsrl violates in {v['dsrl']:.0%} with "
        f"{s['dsrl']:.0%} success (target ≤ 2% and ≥ 90%: "
        f"{mark(v['dsrl'] <= 0.02 and s['dsrl'] >= 0.9)}); nominal in {v['nominal']:.0%}, "
        f"{100 * (v['nominal'] - v['dsrl']):.0f} points more (target ≥ 30: "
        f"{mark(round(v['nominal'] - v['dsrl'], 2) >= 0.3)}); robust in {v['robust']:.0%} with "
        f"{s['robust']:.0%} success (at least as safe as dsrl: "
        f"{mark(v['robust'] <= v['dsrl'])}). Without a shift, "
        + ("no shielded mode violates." if not no_shift else
           f"**{', '.join(no_shift)} violate{'s' if len(no_shift) == 1 else ''}**.")
    )


def hosts(res) -> str:
    """Where one comparison was trained: the hosts its modes' summaries record
    (per-seed results repeat bit for bit on one host only)."""
    trained = {m.get("train", {}).get("machine") for m in res["modes"].values()}
    if None not in trained:
        return f"`{res['env']}`: trained on {'; '.join(sorted(trained))}"
    if "machine" in res:  # runs trained before summaries recorded it, evaluated here
        return f"`{res['env']}`: evaluated on {res['machine']} (training host not recorded)"
    return f"`{res['env']}`: trained on a host it does not record (before session 7)"


def table(envs=ENVS, root: Path | None = None) -> str:
    """The block's body from ``results/<env>/comparison.json`` (or ``root/<env>.json``)."""
    lines = ["| env | shield | shift | violation rate | min h | success rate | return |",
             "|---|---|---|---|---|---|---|"]
    notes, checks, where = [], [], []
    for env in envs:
        path = env_dir(env) / "comparison.json" if root is None else root / f"{env}.json"
        if not path.exists():
            continue
        res = json.loads(path.read_text())
        notes.append(f"`{env}`: {res['seeds']} seeds, {res['episodes']} episodes, "
                     f"ρ = {res['rho']:g}")
        lines += table_rows(res, prefix=f"{env} | ")
        checks.append(claims(res))
        where.append(hosts(res))
    header = ("Mean ± std over seeds; min h is the lowest barrier value over all evaluation "
              "episodes (negative = violated). " + "; ".join(notes) + ". "
              + "; ".join(where) + ".")
    return (header + "\n\n" + "\n".join(checks) + "\n\n" + "\n".join(lines) + "\n")


def replace_block(text: str, body: str, start: str = START, end: str = END) -> str:
    if start not in text or end not in text:
        raise SystemExit(f"README.md lacks the {start} / {end} markers")
    return text[: text.index(start) + len(start)] + "\n" + body + text[text.index(end):]


def timing_line(envs) -> str | None:
    """How long the last ``make reproduce`` took, if it covered exactly ``envs``."""
    path = RESULTS / "reproduce_time.json"
    if not path.exists():
        return None
    t = json.loads(path.read_text())
    if sorted(t.get("envs", [])) != sorted(envs):
        return None
    cached = [e for e in t["envs"] if e not in t.get("trained", [])]
    how = (f"reusing the cached results of {', '.join(cached)}" if cached
           else f"training and evaluating {', '.join(t['envs'])} from scratch")
    return (f"The last `make reproduce` ({how}) took {t['seconds'] / 60:.1f} min on "
            f"{t.get('machine', 'this machine')} (`results/reproduce_time.json`).\n")


def tabled_envs(envs=ENVS) -> list[str]:
    return [e for e in envs if (env_dir(e) / "comparison.json").exists()]


def readme_block(text: str, start: str = START, end: str = END) -> str:
    """What the README holds between two markers."""
    return text[text.index(start) + len(start) + 1: text.index(end)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    readme = README.read_text()
    if args.check and not tabled_envs():
        # A fresh clone has no results/: check against the committed copies.
        body = table(root=COMMITTED)
    else:
        body = table()
    if args.check:
        if replace_block(readme, body) != readme:
            print("README results table is stale: run `python -m experiments.make_table`",
                  file=sys.stderr)
            return 1
        print("README results table is up to date")
        return 0
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "table.md").write_text(body)
    COMMITTED.mkdir(parents=True, exist_ok=True)
    tabled = tabled_envs()
    for env in tabled:
        shutil.copy2(env_dir(env) / "comparison.json", COMMITTED / f"{env}.json")
    readme = replace_block(readme, body)
    line = timing_line(tabled)
    if line is not None and TIME_START in readme:
        readme = replace_block(readme, line, TIME_START, TIME_END)
    README.write_text(readme)
    print("wrote results/table.md and the README table")
    return 0


if __name__ == "__main__":
    sys.exit(main())
