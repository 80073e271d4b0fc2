"""Host-side training driver: chunks, progress, checkpoints, run folders.

Everything here runs between compiled chunks of ``train.make_train_fns``: the
jitted code never sees files, clocks or progress bars. A run folder holds
``config.json``, ``run.json`` (seeds), ``metrics.csv`` (per episode per seed),
``summary.json``, ``checkpoint/`` (the last good state, for ``--resume``),
``policy.msgpack`` (every seed's actor and omega, for acting) and
``learning_curve.png``.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tqdm.auto import tqdm

from dsrl_jax import train
from dsrl_jax.configs import Config
from dsrl_jax.experiment import chunk_store, interrupts, plots, processes, records
from dsrl_jax.experiment.machine import describe
from dsrl_jax.experiment.records import METRIC_COLUMNS, read_metrics  # noqa: F401 (API)
from dsrl_jax.policy import save_policy

CHECKPOINT = "checkpoint"
LOCK = ".lock"
# The whole state (replay buffers included: 189 MB at 32 seeds of the 2x64
# reference networks) is saved at most this often, and always at the end and
# on an interrupt; a run killed without a chance to save loses at most this
# much training, and --resume still continues exactly from the last save.
CHECKPOINT_SECONDS = 60.0


class RunError(RuntimeError):
    """A run cannot start or continue (bad folder, missing checkpoint...)."""


class TrainingDiverged(RuntimeError):
    """A loss or parameter became non-finite; the last good checkpoint is kept."""


def seed_keys(base_seed: int, seeds: int) -> jax.Array:
    """One independent key per seed (every seed starts from different weights)."""
    return jax.random.split(jax.random.PRNGKey(base_seed), seeds)


def _shard_over_seeds(tree, seeds: int):
    """Put the seed axis across devices when there are several (else a no-op);
    across processes, the devices of all of them (``processes``)."""
    devices = jax.devices()
    if len(devices) < 2 or seeds % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.array(devices), ("seed",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    return processes.put_sharded(tree, sharding)


def _check_processes(runs: int) -> None:
    """Across processes every run must have a device of its own block: a
    seed count the devices do not divide would be computed whole on every
    process."""
    devices = jax.device_count()
    if runs % devices:
        raise RunError(f"{runs} runs do not split evenly over the {devices} devices of "
                       f"{processes.count()} processes; pass a multiple of {devices} seeds")


def _complete(ckpt: Path) -> bool:
    """A checkpoint folder whose writing finished (meta.json is written last)."""
    return (ckpt / "state.msgpack").exists() and (ckpt / "meta.json").exists()


def _save_checkpoint(run_dir: Path, state, episodes_done: int, elapsed: float) -> None:
    tmp, final, old = (run_dir / (CHECKPOINT + suffix) for suffix in (".tmp", "", ".old"))
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    (tmp / "state.msgpack").write_bytes(serialization.to_bytes(jax.device_get(state)))
    (tmp / "meta.json").write_text(json.dumps({"episodes_done": episodes_done,
                                               "train_seconds": elapsed}))
    # Two renames, no deletion in between: at every instant a complete
    # checkpoint exists under one of the three names (recover_checkpoint).
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def recover_checkpoint(run_dir) -> bool:
    """Whether ``run_dir`` holds a checkpoint, restoring it first if a save was
    cut between its renames (the newer complete one wins: ``.tmp`` is the
    state after the chunk whose metrics were already appended)."""
    run_dir = Path(run_dir)
    final = run_dir / CHECKPOINT
    if _complete(final):
        return True
    for name in (CHECKPOINT + ".tmp", CHECKPOINT + ".old"):
        candidate = run_dir / name
        if _complete(candidate):
            if final.exists():
                shutil.rmtree(final)
            os.replace(candidate, final)
            return True
    return False


def load_checkpoint(run_dir: Path, template):
    """The saved state (shaped like ``template``) and its metadata; any problem
    with the files is a ``RunError`` naming the file."""
    ckpt = Path(run_dir) / CHECKPOINT
    if not recover_checkpoint(run_dir):
        raise RunError(f"{run_dir} has no checkpoint ({ckpt}/state.msgpack is missing)")
    path = ckpt / "state.msgpack"
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        state = serialization.from_state_dict(template, raw)
    except Exception as exc:  # msgpack, key and structure errors all mean "unreadable"
        raise RunError(f"{path}: unreadable or corrupt ({type(exc).__name__})") from None
    want = [np.shape(x) for x in jax.tree.leaves(template)]
    got = [np.shape(x) for x in jax.tree.leaves(state)]
    if want != got:
        raise RunError(f"{path}: its arrays do not have the shapes of {run_dir}/config.json "
                       "(saved by another config?)")
    meta = _read_json(ckpt / "meta.json", ("episodes_done", "train_seconds"))
    if not (isinstance(meta["episodes_done"], int) and meta["episodes_done"] >= 0):
        raise RunError(f"{ckpt / 'meta.json'}: episodes_done must be an integer >= 0")
    return state, meta


def _read_json(path: Path, keys=()) -> dict:
    """A JSON object with ``keys``, or a ``RunError`` naming the file."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{path} is missing") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RunError(f"{path}: not valid JSON ({type(exc).__name__})") from None
    if not isinstance(data, dict) or any(k not in data for k in keys):
        raise RunError(f"{path}: expected a JSON object with {', '.join(keys) or 'fields'}")
    return data


def read_config(run_dir: Path) -> Config:
    """The run folder's config, or a ``RunError`` naming the file."""
    path = Path(run_dir) / "config.json"
    try:
        return Config.from_dict(_read_json(path))
    except (ValueError, TypeError, KeyError) as exc:
        if isinstance(exc, RunError):
            raise
        raise RunError(f"{path}: not a valid config ({str(exc).splitlines()[0]})") from None


# What a run folder may hold: ``--force`` replaces a folder only if every
# entry is one of these (anything else is a user's file and is never deleted).
RUN_ENTRIES = frozenset({"config.json", "run.json", "metrics.csv", "metrics.csv.tmp",
                         "summary.json", "learning_curve.png", "policy.msgpack",
                         "policy.msgpack.tmp", LOCK, CHECKPOINT,
                         CHECKPOINT + ".tmp", CHECKPOINT + ".old"})


def _foreign_entries(run_dir: Path) -> list[str]:
    def ours(name: str) -> bool:  # evaluate writes eval-<shift>.json beside the run
        return name in RUN_ENTRIES or (name.startswith("eval-") and name.endswith(".json"))

    return sorted(p.name for p in run_dir.iterdir() if not ours(p.name))


def _set_aside(run_dir: Path) -> Path:
    """Move a run folder that ``--force`` replaces out of the way (a sibling
    hidden folder); it is deleted once the new run has saved a checkpoint."""
    if run_dir.is_symlink():
        raise RunError(f"{run_dir} is a symbolic link; --force replaces only real run folders")
    foreign = _foreign_entries(run_dir)
    if foreign:
        shown = ", ".join(foreign[:5]) + (" ..." if len(foreign) > 5 else "")
        raise RunError(f"{run_dir} holds files that are not part of a run ({shown}); "
                       "--force replaces only an empty folder or a run folder")
    aside = run_dir.parent / f".{run_dir.name}.replaced-{os.getpid()}"
    if aside.exists():
        shutil.rmtree(aside)
    os.replace(run_dir, aside)
    return aside


def _check_out_path(run_dir: Path) -> None:
    """A run folder path that can be created and written, or a ``RunError``."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"{run_dir} is a file, not a folder")
    for parent in run_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise RunError(f"{run_dir} lies under {parent}, which is a file")
            if not os.access(parent if not run_dir.exists() else run_dir, os.W_OK):
                raise RunError(f"{run_dir} cannot be written (no permission)")
            break


class _FolderLock:
    """An exclusive lock on a run folder (``flock`` on its ``.lock`` file), held
    while a process trains in it; a second process is refused, not interleaved."""

    def __init__(self, run_dir: Path):
        run_dir.mkdir(parents=True, exist_ok=True)
        self._fh = open(run_dir / LOCK, "a+")  # noqa: SIM115 - held for the run
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._fh.close()
            raise RunError(f"{run_dir} is in use by another training process") from None

    def release(self) -> None:
        if not self._fh.closed:
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()


def _is_empty(run_dir: Path) -> bool:
    return not any(p.name != LOCK for p in run_dir.iterdir())


def _prepare_folder(run_dir: Path, config: Config, resume: bool, force: bool):
    """The run's config and, under ``force``, the old run moved aside (or None)."""
    if resume:
        if not (run_dir / "config.json").exists():
            raise RunError(f"cannot resume: {run_dir} is not a run folder (no config.json)")
        return read_config(run_dir), None
    aside = None
    if not _is_empty(run_dir):
        if not force:
            raise RunError(f"{run_dir} exists; pass --resume to continue it or --force to "
                           "replace it")
        aside = _set_aside(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(config.to_json())
    return config, aside


def _restore_aside(run_dir: Path, aside: Path | None) -> None:
    """Put a replaced run back when the new one stopped before its first checkpoint."""
    if aside is None or not aside.exists():
        return
    shutil.rmtree(run_dir, ignore_errors=True)
    os.replace(aside, run_dir)


def _saved_episodes(run_dir: Path):
    """Episodes of the newest complete checkpoint, read without moving it
    (``recover_checkpoint`` restores it on ``--resume``); None if there is none."""
    for name in ("", ".tmp", ".old"):
        ckpt = run_dir / (CHECKPOINT + name)
        if _complete(ckpt):
            try:
                return json.loads((ckpt / "meta.json").read_text())["episodes_done"]
            except (OSError, ValueError, KeyError, TypeError):
                return "?"
    return None


def _report_interrupt(run_dir: Path, aside: Path | None, log, go_on: str | None = None) -> None:
    """One line saying what an interrupted run left and how to go on
    (``go_on``: the command that continues it, by default ``--resume DIR``)."""
    saved = _saved_episodes(run_dir)
    if go_on is None:
        go_on = f"--resume {run_dir}" + (
            " (on every process, with the same --coordinator flags)"
            if processes.count() > 1 else "")
    if aside is not None:
        log(f"interrupted before the first checkpoint; the replaced run is back in {run_dir}")
    elif not (run_dir / "run.json").exists():
        log(f"interrupted before training started; {run_dir} holds no run")
    elif saved is not None:
        log(f"interrupted: checkpoint after episode {saved} kept in {run_dir}; continue "
            f"with {go_on}")
    else:
        log(f"interrupted before the first checkpoint; {go_on} trains it from episode 0")


def run(config: Config, run_dir, seeds: int = 3, base_seed: int = 0, resume: bool = False,
        force: bool = False, progress: bool = True, log=print, progress_fn=None,
        hypers=None, go_on: str | None = None,
        checkpoint_seconds: float = CHECKPOINT_SECONDS) -> dict:
    """Train ``seeds`` independent learners, checkpointing between chunks.

    Returns the summary dict (also written to ``summary.json``). The state is
    checkpointed after a chunk once ``checkpoint_seconds`` have passed since
    the last save (0: after every chunk), after the last chunk, and on Ctrl-C
    or SIGTERM (the last completed chunk's state); ``resume=True`` continues
    to exactly the parameters an uninterrupted run reaches. The policy file
    is written after every chunk.

    ``progress_fn(episodes_done, metrics)`` is called after every chunk with
    that chunk's metrics (arrays of shape (seeds, episodes)); the default
    shows a progress bar (off with ``progress=False``). The run folder's record
    (``metrics.csv``, the checkpoint, ``policy.msgpack``, ``summary.json`` and
    the learning curve) is written either way.

    ``hypers``, a ``hyper.Hyper`` with a leading axis of P points, trains
    P × ``seeds`` learners in the one compiled program: point p's seed s is
    the folder's run ``p * seeds + s`` (its column ``seed``), every point on
    the same ``seeds`` keys. ``experiment.grid`` builds ``hypers`` and splits
    the folder by point; ``summary.json`` here pools all P × seeds runs.
    ``go_on`` is the command an interrupt names to continue (default
    ``--resume run_dir``).
    """
    run_dir = Path(run_dir)
    if not processes.is_main():
        return _follow(config, run_dir, seeds, base_seed, resume, hypers, checkpoint_seconds)
    try:
        _check_out_path(run_dir)
        if resume and not run_dir.is_dir():
            raise RunError(f"cannot resume: {run_dir} does not exist")
        created = not run_dir.exists()
        lock = _FolderLock(run_dir)
    except RunError:
        processes.main_decides(False)  # the other processes stop too
        raise
    aside = None
    try:
        try:
            config, aside = _prepare_folder(run_dir, config, resume, force)
        except BaseException:
            processes.main_decides(False)  # the other processes stop too
            raise
        processes.main_decides(True)
        if aside is not None:  # the held lock moved with the old folder
            lock.release()
            lock = _FolderLock(run_dir)
        return _run(config, run_dir, seeds, base_seed, resume, progress, log, aside,
                    progress_fn, hypers, checkpoint_seconds)
    except BaseException as exc:
        if isinstance(exc, KeyboardInterrupt):
            # Anywhere after the folder exists: set-up, the first compile, a chunk.
            _report_interrupt(run_dir, aside, log, go_on)
        elif isinstance(exc, RunError) and created and not recover_checkpoint(run_dir):
            # Refused before anything was trained (e.g. a chunk too large for
            # memory): a folder this call created holds nothing worth keeping.
            shutil.rmtree(run_dir, ignore_errors=True)
        _restore_aside(run_dir, aside)
        raise
    finally:
        lock.release()


def _follow(config, run_dir, seeds, base_seed, resume, hypers, checkpoint_seconds):
    """A process other than the main one: it trains its block of seeds in the
    same loop, with the main process's config, and writes nothing."""
    if not processes.main_decides(False):
        raise RunError(f"the main process refused {run_dir} (its message says why)")
    _run(config, run_dir, seeds, base_seed, resume, False, lambda *_: None, None,
         lambda *_: None, hypers, checkpoint_seconds)
    return None


def _points(hypers) -> int:
    return 1 if hypers is None else int(jax.tree.leaves(hypers)[0].shape[0])


def _main_plan(config, run_dir, seeds, base_seed, resume, hypers) -> dict:
    """What the main process reads from (or writes into) the folder before the
    state exists: the config, the seeds and, on --resume, their checks."""
    meta_path = run_dir / "run.json"
    points = _points(hypers)
    if resume:
        meta = _read_json(meta_path, ("seeds", "base_seed"))
        seeds, base_seed = meta["seeds"], meta["base_seed"]
        if not (isinstance(seeds, int) and seeds >= 1 and isinstance(base_seed, int)):
            raise RunError(f"{meta_path}: seeds must be an integer >= 1 and base_seed an "
                           "integer")
        if meta.get("points", 1) != points:
            raise RunError(f"{run_dir} trains {meta.get('points', 1)} grid point(s), not "
                           f"{points}: resume a grid with python -m dsrl_jax sweep --resume "
                           "on its sweep folder")
        problem = records.metrics_problem(run_dir, required=recover_checkpoint(run_dir))
        if problem:
            raise RunError(problem)
    else:
        meta = {"seeds": seeds, "base_seed": base_seed}
        meta_path.write_text(json.dumps(meta if hypers is None else {**meta, "points": points}))
    return {"config": config.to_dict(), "seeds": seeds, "base_seed": base_seed,
            "resume": resume, "points": points}


def _shared(plan_of_main, mine: dict | None = None) -> dict:
    """The main process's plan (a JSON object) on every process; a RunError on
    every process when the main one refused (``{"error": ...}``) or when a
    process's own ``mine`` entries differ from the main's."""
    plan = json.loads(processes.main_text(json.dumps(plan_of_main)))
    if "error" in plan:
        raise RunError(plan["error"] if processes.is_main() else f"process 0: {plan['error']}")
    differ = [k for k, v in (mine or {}).items() if plan[k] != v]
    if not processes.every(not differ):
        where = (f"process {processes.index()} differs from process 0 in {', '.join(differ)}"
                 if differ else "another process differs from process 0")
        raise RunError(f"every process of a run needs the same --resume and grid; {where}")
    return plan


def _run(config, run_dir, seeds, base_seed, resume, progress, log, aside, progress_fn, hypers,
         checkpoint_seconds):
    points = _points(hypers)
    main = processes.is_main()
    plan = {}
    if main:
        try:
            plan = _main_plan(config, run_dir, seeds, base_seed, resume, hypers)
        except RunError as exc:
            plan = {"error": str(exc)}
    # The other processes take the main one's config and seeds (from its folder on --resume).
    plan = _shared(plan, {"resume": resume, "points": points})
    config = Config.from_dict(plan["config"])
    seeds, base_seed = plan["seeds"], plan["base_seed"]
    if processes.count() > 1:
        _check_processes(seeds * points)
    fns = train.make_train_fns(config)
    chunk_fn = jax.jit(jax.vmap(fns.run_chunk, in_axes=(0, None, None)), static_argnums=2)
    keys = seed_keys(base_seed, seeds)
    if hypers is None:
        state = jax.jit(jax.vmap(fns.init))(keys)
    else:  # every point on the same seed keys: the points differ in hyper only
        flat = jax.tree.map(lambda x: jnp.repeat(x, seeds, axis=0), hypers)
        state = jax.jit(jax.vmap(fns.init))(jnp.tile(keys, (points, 1)), flat)
    runs = points * seeds
    ck = {"done": 0, "elapsed": 0.0, "loaded": False}
    if resume and main:
        try:
            if recover_checkpoint(run_dir):
                state, meta = load_checkpoint(run_dir, jax.device_get(state))
                ck = {"done": meta["episodes_done"], "elapsed": meta["train_seconds"],
                      "loaded": True}
                if ck["done"] >= config.episodes and (run_dir / "summary.json").exists():
                    log(f"{run_dir} has trained all {config.episodes} episodes; nothing to "
                        "resume")
                    ck["finished"] = True
                else:
                    records.truncate_metrics(run_dir, ck["done"])
            else:  # stopped before its first checkpoint: start it from episode 0
                log(f"{run_dir} has no checkpoint yet; training it from episode 0")
                records.truncate_metrics(run_dir, 0)
        except RunError as exc:
            ck = {"error": str(exc)}
    ck = _shared(ck)
    done, elapsed = int(ck["done"]), float(ck["elapsed"])
    if ck.get("finished"):
        return _read_json(run_dir / "summary.json") if main else None
    if ck["loaded"]:  # the main process's checkpoint, on every process
        state = processes.main_value(jax.device_get(state))
    state = _shard_over_seeds(state, runs)
    first_done = done

    compiled, compile_seconds, loaded_chunks = {}, 0.0, 0
    config_json = config.to_json()

    def executable(length: int):
        nonlocal compile_seconds, loaded_chunks
        if length not in compiled:
            t = time.perf_counter()
            # A chunk stored by an earlier run of this program needs no trace.
            compiled[length], loaded = chunk_store.compiled_chunk(
                config_json, fns.env, state, length,
                lambda: chunk_fn.lower(state, np.int32(0), length).compile())
            loaded_chunks += loaded
            compile_seconds += time.perf_counter() - t
            problem = _memory_problem(compiled[length], config)
            if not processes.every(problem is None):  # each process has its own memory
                raise RunError(problem or "another process of this run refused its chunk: "
                               "it needs more memory than that machine has")
        return compiled[length]

    bar = ProgressBar(config.episodes, done, progress)
    progress_fn = bar if progress_fn is None else progress_fn
    steps_per_s = 0.0
    saved, last_save = done, time.monotonic()
    loop_start, loop_compile = time.perf_counter(), compile_seconds

    def save():
        nonlocal saved, last_save, aside
        host = processes.to_host(state)  # every process takes part in the gather
        if main:
            _save_checkpoint(run_dir, host, done, elapsed)
        saved, last_save = done, time.monotonic()
        if aside is not None:  # the new run has a checkpoint: the old one can go
            shutil.rmtree(aside, ignore_errors=True)
            aside = None

    try:
        while done < config.episodes:
            length = min(config.chunk_episodes, config.episodes - done)
            fn = executable(length)
            interrupts.raise_pending()  # one swallowed while tracing, or in the last chunk's Python
            t = time.perf_counter()
            new_state, metrics = fn(state, np.int32(done))
            metrics = processes.to_host(metrics)
            dt = time.perf_counter() - t
            _check_finite(metrics, done)
            steps_per_s = runs * length * fns.env.horizon / dt
            if main:
                records.append_metrics(run_dir, records.metric_rows(metrics, done, steps_per_s))
            # One statement (no interrupt lands inside it): the state, its
            # episode count and time move together, so an interrupt's save is
            # consistent; metrics rows past a save are dropped on --resume.
            state, elapsed, done = new_state, elapsed + dt, done + length
            policy = processes.to_host((state.learner.actor_params, state.omega))
            if main:
                save_policy(run_dir, *policy)
            if processes.main_decides(done >= config.episodes
                                      or time.monotonic() - last_save >= checkpoint_seconds):
                save()
            if main:
                progress_fn(done, {**metrics, "steps_per_s": steps_per_s})
    except KeyboardInterrupt:
        bar.close()
        # Across processes an interrupt reaches each one at its own moment, so
        # none can count on the others for a gather: the last periodic
        # checkpoint is what resumes.
        if done > saved and processes.count() == 1:  # keep the last completed chunk
            save()
        raise
    bar.close()
    if not main:  # the main process says whether it wrote the summary
        if not processes.main_decides(False):
            raise RunError("process 0 could not write the run's summary (its message says why)")
        return None
    written = False
    try:
        loop_seconds = time.perf_counter() - loop_start - (compile_seconds - loop_compile)
        summary = summarise(run_dir, config, runs, compile_seconds, elapsed)
        summary["chunks_loaded"] = loaded_chunks  # of the compiled chunk lengths, from the store
        if loop_seconds > 0 and done > first_done:
            # What the user gets: this call's trained steps over its loop's wall
            # time (compiles excluded, checkpoints and records included).
            summary["wall_steps_per_s"] = (runs * (done - first_done) * fns.env.horizon
                                           / loop_seconds)
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        written = True
    finally:
        processes.main_decides(written)
    try:
        plots.learning_curve(run_dir)
    except Exception as exc:  # plotting must never lose a finished run
        log(f"warning: learning curve not drawn: {exc}")
    return summary


class ProgressBar:
    """The default ``progress_fn``: a tqdm bar with the last episode's figures."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self._done = initial
        self._bar = tqdm(total=total, initial=initial, unit="ep", disable=not enabled,
                         dynamic_ncols=True)

    def __call__(self, episodes_done: int, metrics) -> None:
        self._bar.update(episodes_done - self._done)
        self._done = episodes_done
        ret = float(np.mean(metrics["eval_return"][:, -1]))
        succ = float(np.mean(metrics["eval_success_rate"][:, -1]))
        viol = int(np.sum(metrics["violations"][:, -1]))
        self._bar.set_postfix_str(f"return {ret:.1f} success {succ:.2f} violations {viol} "
                                  f"{metrics['steps_per_s']:.0f} steps/s")

    def close(self) -> None:
        self._bar.close()


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not a POSIX system
        return None


def _memory_problem(executable, config: Config) -> str | None:
    """Why a chunk's compiled program cannot run here: it needs more memory
    than the machine has (XLA's own count of its buffers), found before it
    runs: the episode scans keep per-step arrays, so a long ``env.horizon``
    grows them without bound, and running out of memory mid-chunk loses the
    chunk. Without a count (jax returns None on backends that keep none) or a
    known memory size there is nothing to compare: None, and the chunk runs."""
    total, stats = _physical_memory(), executable.memory_analysis()
    if total is None or stats is None:
        return None
    need = (stats.temp_size_in_bytes + stats.argument_size_in_bytes
            + stats.output_size_in_bytes - stats.alias_size_in_bytes)
    if need <= total:
        return None
    return (f"one chunk needs {need / 2**30:.1f} GiB (env.horizon {config.env_config.horizon}, "
            f"buffer_capacity {config.buffer_capacity}, chunk_episodes "
            f"{config.chunk_episodes}, all seeds); this machine has {total / 2**30:.1f} GiB")


def _check_finite(metrics, first_episode: int) -> None:
    finite = np.asarray(metrics["finite"])
    if not finite.all():
        seed, ep = np.argwhere(~finite)[0]
        raise TrainingDiverged(
            f"non-finite loss or parameter in seed {seed} at episode {first_episode + ep}; "
            f"the last good checkpoint (after episode {first_episode}) is kept"
        )


def summarise(run_dir, config: Config, seeds: int, compile_seconds: float,
              train_seconds: float) -> dict:
    """Final-window figures over the last 10% of episodes (at least 5), and
    the whole run's violations (``whole_run``)."""
    rows = records.read_metrics(run_dir)
    last = max(r["episode"] for r in rows)
    window = max(5, config.episodes // 10)
    tail = [r for r in rows if r["episode"] > last - window]

    def per_seed(col):
        return [float(np.mean([r[col] for r in tail if r["seed"] == s])) for s in range(seeds)]

    out = {"env": config.env, "shield": config.shield, "seeds": seeds,
           "episodes": config.episodes, "final_window": window}
    for col, name in [("eval_return", "return"), ("eval_success_rate", "success_rate"),
                      ("eval_violation_rate", "violation_rate"), ("return", "train_return"),
                      ("violations", "train_violations_per_episode")]:
        vals = per_seed(col)
        out[name] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "per_seed": vals}
    out["train_violation_steps_total"] = float(sum(r["violations"] for r in rows))
    # Whole-run safety, not only the final window: early policies press
    # hardest against the barrier.
    by_seed = [[r for r in rows if r["seed"] == s] for s in range(seeds)]
    out["whole_run"] = {
        "train_violating_episodes": [sum(r["violations"] > 0 for r in rs) for rs in by_seed],
        "eval_violating_episodes": [sum(r["eval_violation_rate"] > 0 for r in rs)
                                    for rs in by_seed],
        "train_min_h": [min(r["min_h"] for r in rs) for rs in by_seed],
        "eval_min_h": [min(r["eval_min_h"] for r in rs) for rs in by_seed],
    }
    out["steps_per_s"] = float(rows[-1]["steps_per_s"])
    # Per-seed results hold on one host only (see dsrl_jax.machine).
    out["machine"] = describe()
    out["compile_seconds"] = compile_seconds
    out["train_seconds"] = train_seconds
    n = config.make_env().state_size
    out["omega_final"] = [[r[f"omega_{i}"] for i in range(n)]
                          for r in rows if r["episode"] == last]
    return out
