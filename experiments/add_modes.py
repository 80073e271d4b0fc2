"""Add shield modes to a committed comparison without retraining the others.

Trains and evaluates ``--modes`` (keys of ``compare.MODES``, with their deployed
modes) of an env's current default config, ``--seeds`` seeds, in
``results/<env>-added/`` (``compare.compare``), then writes the committed
comparison ``docs/results/<env>.json`` with those modes' entries added or
replaced and every other entry kept as it was. Each entry records the machine
it was trained and evaluated on, so the runs table lists every machine a
comparison's modes came from.

Refused (one line, exit 2) when the committed comparison was made with another
config or seed count: its modes and the new ones would not be comparable.

Run: .venv/bin/python -m experiments.add_modes --env quad --modes dsrl-margin
"""

from __future__ import annotations

import argparse
import json
import sys

from dsrl_jax import configs
from dsrl_jax.experiment import compare
from dsrl_jax.experiment.runner import RunError
from experiments.common import COMMITTED, ENVS, JOBS, RESULTS, SEEDS, write_json


def add_modes(env: str, modes: tuple[str, ...], seeds: int = SEEDS) -> dict:
    """The committed comparison of ``env`` with ``modes`` (re)trained and merged in."""
    path = COMMITTED / f"{env}.json"
    base = json.loads(path.read_text())
    config = configs.get(env)
    if not compare.is_current(base["config"], config) or base["seeds"] != seeds:
        raise ValueError(f"{path} was made with another config or seed count than {env}'s "
                         f"default with {seeds} seeds: retrain it (make compare ENV={env})")
    added = compare.compare(config, RESULTS / f"{env}-added", seeds=seeds, modes=modes,
                            jobs=JOBS)
    merged = {**base, "modes": {**base["modes"], **added["modes"]}}
    write_json(path, merged)
    return merged


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, choices=ENVS)
    parser.add_argument("--modes", required=True,
                        help=f"comma-separated, of: {', '.join(compare.MODES)}")
    args = parser.parse_args(argv)
    modes = tuple(m for m in args.modes.split(",") if m)
    unknown = [m for m in modes if m not in compare.MODES]
    if unknown or not modes:
        print(f"error: unknown mode(s) {', '.join(unknown) or '(none given)'}; valid: "
              f"{', '.join(compare.MODES)}", file=sys.stderr)
        return 2
    try:
        merged = add_modes(args.env, modes)
    except (ValueError, RunError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{COMMITTED / (args.env + '.json')}: modes {', '.join(merged['modes'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
