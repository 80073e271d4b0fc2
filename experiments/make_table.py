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


def table(envs=ENVS) -> str:
    lines = ["| env | shield | shift | violation rate | min h | success rate | return |",
             "|---|---|---|---|---|---|---|"]
    notes = []
    for env in envs:
        path = env_dir(env) / "comparison.json"
        if not path.exists():
            continue
        res = json.loads(path.read_text())
        notes.append(f"`{env}`: {res['seeds']} seeds, {res['episodes']} episodes, "
                     f"ρ = {res['rho']:g}")
        lines += table_rows(res, prefix=f"{env} | ")
    header = ("Mean ± std over seeds; min h is the lowest barrier value over all evaluation "
              "episodes (negative = violated). " + "; ".join(notes) + ".")
    return header + "\n\n" + "\n".join(lines) + "\n"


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
