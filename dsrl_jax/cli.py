"""Command line: ``python -m dsrl_jax {train,sweep} ...``.

Bad input (unknown env or shield, an invalid override, an existing output
folder) ends with exit code 2 and one line saying what is valid; no traceback.
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from pathlib import Path

from dsrl_jax import configs, envs
from dsrl_jax.shield import MODES


class UsageError(Exception):
    """Bad command-line input: reported in one line with exit code 2."""


def _parse_value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare string such as a noise name


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise UsageError(f"override {pair!r} must look like field=value "
                             "(e.g. episodes=50, ddpg.actor_lr=3e-4, env.dt=0.02)")
        out[key.strip()] = _parse_value(value.strip())
    return out


def build_config(env: str, shield: str | None, episodes: int | None, pairs: list[str]):
    if env not in envs.names():
        raise UsageError(f"unknown env {env!r}; valid: {', '.join(envs.names())}")
    if shield is not None and shield not in MODES:
        raise UsageError(f"unknown shield {shield!r}; valid: {', '.join(MODES)}")
    config = configs.get(env)
    extra = _overrides(pairs)
    if shield is not None:
        extra["shield"] = shield
    if episodes is not None:
        extra["episodes"] = episodes
    try:
        return config.override(**extra) if extra else config
    except (ValueError, TypeError) as exc:
        raise UsageError(str(exc).splitlines()[0]) from None


def _train(args) -> int:
    from dsrl_jax import runner

    if args.resume:
        run_dir, config = Path(args.resume), None
    else:
        config = build_config(args.env, args.shield, args.episodes, args.set)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.out or f"runs/{config.env}-{config.shield}-{stamp}")
    try:
        summary = runner.run(config, run_dir, seeds=args.seeds, base_seed=args.seed,
                             resume=bool(args.resume), force=args.force,
                             progress=not args.quiet)
    except runner.RunError as exc:
        raise UsageError(str(exc)) from None
    except runner.TrainingDiverged as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    print(f"{run_dir}: success {summary['success_rate']['mean']:.2f} "
          f"violation rate {summary['violation_rate']['mean']:.3f} "
          f"return {summary['return']['mean']:.1f} "
          f"({summary['steps_per_s']:.0f} steps/s, compile {summary['compile_seconds']:.1f} s)")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dsrl_jax", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, help_text, default_seeds in (("train", "train one shield mode", 3),
                                           ("sweep", "train many seeds at once (vmap)", 8)):
        t = sub.add_parser(name, help=help_text)
        t.add_argument("--env", default="dubins1", help=f"one of {', '.join(envs.names())}")
        t.add_argument("--shield", default=None, help=f"one of {', '.join(MODES)}")
        t.add_argument("--seeds", type=int, default=default_seeds)
        t.add_argument("--seed", type=int, default=0, help="base seed of the sweep")
        t.add_argument("--episodes", type=int, default=None)
        t.add_argument("--out", default=None, help="run folder (default: a new one in runs/)")
        t.add_argument("--resume", default=None, metavar="DIR", help="continue a run folder")
        t.add_argument("--force", action="store_true", help="overwrite an existing --out")
        t.add_argument("--quiet", action="store_true", help="no progress bar")
        t.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                       help="config overrides, e.g. ddpg.actor_lr=3e-4 env.dt=0.02")
        t.set_defaults(func=_train)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if getattr(args, "seeds", 1) < 1:
            raise UsageError(f"--seeds must be >= 1, got {args.seeds}")
        return args.func(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
