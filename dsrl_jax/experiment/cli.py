"""Command line: ``python -m dsrl_jax {train,sweep,evaluate,compare} ...``.

Bad input (unknown env or shield, an invalid override, an existing output
folder) ends with exit code 2 and one line saying what is valid; no traceback.
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
import time
import traceback
from pathlib import Path

from dsrl_jax import configs, envs, evaluate, hyper
from dsrl_jax.experiment import (
    chunk_store,
    compare,
    grid,
    interrupts,
    processes,
    runner,
    xla_cache,
)
from dsrl_jax.policy import PolicyFileError
from dsrl_jax.shield import MODES


class UsageError(Exception):
    """Bad command-line input: reported in one line with exit code 2."""


def _parse_value(text: str):
    # true/false in any case are the booleans a shell user means; a string
    # "false" would be truthy, and the config validators refuse it.
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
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


DEFAULT_ENV, DEFAULT_SHIELD = "dubins1", "dsrl"


def _refuse_flags_on_resume(args, what: str, hint: str = "") -> None:
    """A resumed run or sweep continues with what it saved; a flag that would
    be silently ignored is refused instead."""
    given = [flag for flag, value in (
        ("--grid", getattr(args, "grid", None)), ("--set", args.set or None),
        ("--shield", args.shield), ("--episodes", args.episodes), ("--env", args.env),
        ("--seeds", args.seeds), ("--seed", args.seed), ("--out", args.out),
        ("--force", args.force or None)) if value is not None]
    if given:
        raise UsageError(f"--resume continues {what}; {', '.join(given)} cannot change "
                         f"it{hint}")


def _training(start):
    """``(start(), None)``, or ``(None, exit code)``: a refused folder is a usage
    error (exit 2), a divergence exits 1, an interrupt with its signal's code."""
    try:
        return start(), None
    except runner.RunError as exc:
        raise UsageError(str(exc)) from None
    except runner.TrainingDiverged as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None, 1
    except processes.ProcessLost as exc:
        print(f"error: {exc}; the same command with --resume on every process continues from "
              "the last checkpoint", file=sys.stderr)
        return None, 1
    except KeyboardInterrupt as exc:
        return None, interrupts.exit_code(exc)


def _train(args) -> int:
    if args.resume:
        # A resumed run continues with the config, seeds and folder saved in it;
        # a flag given here would be silently ignored, so refuse it.
        _refuse_flags_on_resume(args, "a run with its saved config.json and run.json",
                                " (start a new --out instead)")
        run_dir, config = Path(args.resume), None
    else:
        if args.episodes is not None and args.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
        config = build_config(args.env or DEFAULT_ENV, args.shield or DEFAULT_SHIELD,
                              args.episodes, args.set)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.out or f"runs/{config.env}-{config.shield}-{stamp}")
    seeds = args.default_seeds if args.seeds is None else args.seeds
    summary, code = _training(lambda: runner.run(
        config, run_dir, seeds=seeds, base_seed=0 if args.seed is None else args.seed,
        resume=bool(args.resume), force=args.force, progress=not args.quiet,
        checkpoint_seconds=args.checkpoint_every))
    if code is not None:
        return code
    if summary is None:  # another process of a multi-process run: the main one reports
        print(f"process {processes.index()}: trained its seeds; process 0 wrote {run_dir}")
        return 0
    print(f"{run_dir}: success {summary['success_rate']['mean']:.2f} "
          f"violation rate {summary['violation_rate']['mean']:.3f} "
          f"return {summary['return']['mean']:.1f} "
          f"({summary['steps_per_s']:.0f} steps/s, compile {summary['compile_seconds']:.1f} s)")
    return 0


def _sweep(args) -> int:
    grid_resume = bool(args.resume) and (Path(args.resume) / grid.GRID_FILE).exists()
    if args.resume and args.grid is not None and not grid_resume:
        # --grid would start a new sweep and silently drop --resume.
        what = "is not a grid sweep (no " + grid.GRID_FILE + ")" if Path(args.resume).exists() \
            else "does not exist"
        raise UsageError(f"--resume {args.resume} {what}; --grid starts a new sweep: give it "
                         "a new --out instead")
    if args.grid is None and not grid_resume:
        if args.shifts is not None or args.eval_episodes is not None:
            raise UsageError("--shifts and --eval-episodes apply to a --grid sweep only")
        return _train(args)  # a seed sweep: train with more seeds
    shifts = tuple(s for s in (args.shifts or ",".join(grid.DEFAULT_SHIFTS)).split(",") if s)
    bad = [s for s in shifts if s not in evaluate.SHIFTS]
    if bad or not shifts:
        raise UsageError(f"unknown --shifts {','.join(bad) or repr(args.shifts)}; valid: "
                         f"{', '.join(evaluate.SHIFTS)}")
    eval_episodes = 32 if args.eval_episodes is None else args.eval_episodes
    if eval_episodes < 1:
        raise UsageError(f"--eval-episodes must be >= 1, got {eval_episodes}")
    if grid_resume:
        _refuse_flags_on_resume(args, "a sweep with its saved grid.json and config")
        config, values, out = None, None, Path(args.resume)
    else:
        if args.episodes is not None and args.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
        config = build_config(args.env or DEFAULT_ENV, args.shield or DEFAULT_SHIELD,
                              args.episodes, args.set)
        try:
            values = grid.parse(args.grid or [])
            grid.points(config, values)  # every point's config is valid before anything runs
        except ValueError as exc:
            raise UsageError(str(exc).splitlines()[0]) from None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path(args.out or f"runs/{config.env}-{config.shield}-grid-{stamp}")
    result, code = _training(lambda: grid.run(
        config, values, out, seeds=4 if args.seeds is None else args.seeds,
        base_seed=0 if args.seed is None else args.seed, resume=grid_resume, force=args.force,
        shifts=shifts, eval_episodes=eval_episodes, progress=not args.quiet,
        checkpoint_seconds=args.checkpoint_every))
    if code is not None:
        return code
    print(grid.markdown_table(result))
    print(f"{out}: {len(result['points'])} points x {result['seeds']} seeds, "
          f"{result['steps_per_s']:.0f} steps/s, compile {result['compile_seconds']:.1f} s")
    return 0


def _evaluate(args) -> int:
    shifts = evaluate.SHIFTS if args.shift == "all" else (args.shift,)
    if args.shift != "all" and args.shift not in evaluate.SHIFTS:
        raise UsageError(f"unknown shift {args.shift!r}; valid: {', '.join(evaluate.SHIFTS)}, all")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if args.shield is not None and args.shield not in MODES:
        raise UsageError(f"unknown shield {args.shield!r}; valid: {', '.join(MODES)}")
    for shift in shifts:
        try:
            res = evaluate.evaluate_run(args.run, shift, args.episodes, shield=args.shield)
        except (runner.RunError, PolicyFileError, FileNotFoundError) as exc:
            raise UsageError(str(exc).splitlines()[0]) from None
        a = res["across_seeds"]
        behind = f" behind the {args.shield} shield" if args.shield else ""
        print(f"{args.run} {shift}{behind}: violation rate {a['violation_rate']['mean']:.3f} "
              f"success {a['success_rate']['mean']:.2f} min h {res['pooled']['min_h']:.3f} "
              f"return {a['mean_return']['mean']:.1f}")
    return 0


def _compare(args) -> int:
    config = build_config(args.env, None, args.episodes, args.set)
    try:
        if args.jobs < 1:
            raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
        modes = tuple(m for m in args.modes.split(",") if m)
        unknown = [m for m in modes if m not in compare.MODES]
        if unknown or not modes:
            raise UsageError(f"unknown --modes {','.join(unknown) or repr(args.modes)}; "
                             f"valid: {', '.join(compare.MODES)}")
        res = compare.compare(config, args.out, seeds=args.seeds, modes=modes,
                              episodes_eval=args.eval_episodes, force=args.force,
                              progress=not args.quiet, jobs=args.jobs)
    except runner.RunError as exc:
        raise UsageError(str(exc)) from None
    except KeyboardInterrupt as exc:
        return interrupts.exit_code(exc)
    print(compare.markdown_table(res))
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dsrl_jax", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, help_text, default_seeds in (("train", "train one shield mode", 3),
                                           ("sweep", "train many seeds at once (vmap)", 8)):
        t = sub.add_parser(name, help=help_text)
        t.add_argument("--env", default=None,
                       help=f"one of {', '.join(envs.names())} (default {DEFAULT_ENV})")
        t.add_argument("--shield", default=None,
                       help=f"one of {', '.join(MODES)} (default {DEFAULT_SHIELD}, as make train)")
        t.add_argument("--seeds", type=int, default=None,
                       help=f"independent seeds trained at once (default {default_seeds})")
        t.add_argument("--seed", type=int, default=None, help="base seed of the sweep (default 0)")
        t.add_argument("--episodes", type=int, default=None,
                       help="training episodes (default: the env's tuned config)")
        t.add_argument("--out", default=None, help="run folder (default: a new one in runs/)")
        t.add_argument("--resume", default=None, metavar="DIR",
                       help="continue a run folder with its saved config and seeds")
        t.add_argument("--force", action="store_true",
                       help="replace an existing --out that holds a run (nothing else)")
        t.add_argument("--quiet", action="store_true", help="no progress bar")
        t.add_argument("--checkpoint-every", type=float, default=runner.CHECKPOINT_SECONDS,
                       metavar="SECONDS",
                       help="save the whole state (replay buffers included) at most this "
                            "often, and always at the end and on Ctrl-C or kill (default "
                            f"{runner.CHECKPOINT_SECONDS:g}; 0: after every chunk)")
        t.add_argument("--set", nargs="*", action="extend", default=[], metavar="FIELD=VALUE",
                       help="config overrides, e.g. ddpg.actor_lr=3e-4 env.dt=0.02")
        t.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="train across processes (jax.distributed): process 0's address; "
                            "every process runs the same command with its --process-id")
        t.add_argument("--num-processes", type=int, default=None, metavar="N",
                       help="processes of a multi-process run")
        t.add_argument("--process-id", type=int, default=None, metavar="I",
                       help="this process's index, 0 to N-1 (0 writes the run folder)")
        t.set_defaults(func=_train, default_seeds=default_seeds)
        if name == "sweep":
            t.add_argument("--grid", nargs="*", action="extend", default=None,
                           metavar="NAME=V1,V2",
                           help="train the product of these values x --seeds in one program "
                                f"(NAME one of {', '.join(hyper.FIELDS)}; seeds default 4)")
            t.add_argument("--shifts", default=None,
                           help="evaluation shifts of a --grid sweep, comma-separated "
                                f"(default {','.join(grid.DEFAULT_SHIFTS)})")
            t.add_argument("--eval-episodes", type=int, default=None,
                           help="evaluation episodes per seed and shift direction (default 32)")
            t.set_defaults(func=_sweep)
    e = sub.add_parser("evaluate", help="evaluate a run folder under a distribution shift")
    e.add_argument("--run", required=True, help="run folder")
    e.add_argument("--shift", default="all", help=f"{', '.join(evaluate.SHIFTS)} or all")
    e.add_argument("--episodes", type=int, default=32, help="episodes per seed (and direction)")
    e.add_argument("--shield", default=None,
                   help=f"evaluate the run's policy behind another shield: one of "
                        f"{', '.join(MODES)} (default: the run's own)")
    e.set_defaults(func=_evaluate)
    c = sub.add_parser("compare", help="train every shield mode and evaluate under all shifts, "
                                        "each shielded policy also behind robust (<mode>+robust)")
    c.add_argument("--env", default="dubins1",
                   help=f"one of {', '.join(envs.names())} (default dubins1)")
    c.add_argument("--seeds", type=int, default=5, help="seeds per shield mode (default 5)")
    c.add_argument("--episodes", type=int, default=None, help="training episodes")
    c.add_argument("--eval-episodes", type=int, default=32,
                   help="evaluation episodes per seed and shift direction (default 32)")
    c.add_argument("--modes", default=",".join(compare.MODES),
                   help="comma-separated shield modes, dsrl as dsrl-<omega objective> for "
                        "the objectives after the paper's (default all: "
                        f"{','.join(compare.MODES)})")
    c.add_argument("--out", required=True, help="folder of the comparison (one run per mode)")
    c.add_argument("--force", action="store_true", help="retrain modes that already finished")
    c.add_argument("--quiet", action="store_true", help="no progress bars")
    c.add_argument("--jobs", type=int, default=1,
                   help="modes trained at once, in separate processes (2 suits 2 cores)")
    c.add_argument("--set", nargs="*", action="extend", default=[], metavar="FIELD=VALUE",
                   help="config overrides, as for train")
    c.set_defaults(func=_compare)
    return p


def _join_processes(args) -> None:
    """Join a multi-process run when --coordinator, --num-processes and
    --process-id are given (all three or none)."""
    given = [getattr(args, k, None) for k in ("coordinator", "num_processes", "process_id")]
    if all(v is None for v in given):
        return
    if any(v is None for v in given):
        raise UsageError("a multi-process run needs --coordinator, --num-processes and "
                         "--process-id together")
    coordinator, n, i = given
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
    if n < 1 or not 0 <= i < n:
        raise UsageError(f"--num-processes must be >= 1 and --process-id in [0, {n}), got "
                         f"{n} and {i}")
    grid_resume = args.command == "sweep" and args.resume and \
        (Path(args.resume) / grid.GRID_FILE).exists()
    if getattr(args, "grid", None) is not None or grid_resume:
        raise UsageError("--grid sweeps run in one process; drop --coordinator")
    processes.initialize(coordinator, n, i)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        _join_processes(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if argv is None:  # run as a program: SIGTERM stops it like Ctrl-C (exit 143)
        interrupts.interrupt_on_sigterm()
        xla_cache.enable()
        chunk_store.enable()  # after the XLA cache, whose folder it shares
    try:
        if getattr(args, "seeds", None) is not None and args.seeds < 1:
            raise UsageError(f"--seeds must be >= 1, got {args.seeds}")
        if not getattr(args, "checkpoint_every", 0.0) >= 0:
            raise UsageError(f"--checkpoint-every must be >= 0 seconds, got "
                             f"{args.checkpoint_every}")
        code = args.func(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BaseException:
        if processes.count() == 1:
            raise
        # Leave at once: a process that waits in jax.distributed's shutdown
        # barrier keeps the others waiting in their collectives.
        traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)
    if argv is None and processes.count() > 1 and code != 0:
        # jax.distributed's shutdown waits for every process at a barrier; one
        # that is gone makes it hang until a heartbeat timeout, then abort.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    if argv is None and code in interrupts.EXIT_CODES:
        # An interrupt can land while XLA is compiling; tearing the
        # interpreter down with that compile's objects half built segfaults
        # (exit -11 after the files were written). Everything is on disk, so
        # the program ends here without the teardown.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
