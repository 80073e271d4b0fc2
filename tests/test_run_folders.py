"""A run folder's life cycle through the CLI: the lock, resume, and one line
with exit code 2 for every file or input problem (never a traceback)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from dsrl_jax import configs, dro, evaluate
from dsrl_jax.experiment import cli, compare, machine, runner, xla_cache

# A run folder's life cycle does not depend on the env: the probe's one-
# dimensional plant is the quickest to compile.
TINY_SET = ["episodes=2", "chunk_episodes=2", "warmup_steps=30", "buffer_capacity=500",
            "env.horizon=20", "ddpg.batch_size=16", "ddpg.actor_hidden=(16,)",
            "ddpg.critic_hidden=(16,)"]
TINY = ["--env", "probe", "--shield", "nominal", "--seeds", "1", "--quiet", "--set", *TINY_SET]


def one_line_exit_2(argv, capsys, match):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert match in err, err


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "done"
    assert cli.main(["train", "--out", str(run_dir), *TINY]) == 0
    return run_dir


def copy_run(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_two_trainings_on_one_folder_one_is_refused(finished, tmp_path):
    """Started together on one --out: the folder lock lets exactly one train;
    the other exits 2 (in use, or the folder exists once the first is done).
    (``finished`` trains first, so both load its compiled chunk from the cache.)"""
    out = tmp_path / "race"
    cmd = [sys.executable, "-m", "dsrl_jax", "train", "--out", str(out), *TINY]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    loser = next(err for rc, err in results if rc == 2)
    assert "in use" in loser or "exists" in loser
    rows = runner.read_metrics(out)
    assert [(r["episode"], r["seed"]) for r in rows] == [(0, 0), (1, 0)]


def test_a_signal_during_the_first_compile_exits_143_with_a_way_on(tmp_path):
    """SIGTERM while the first chunk is traced and compiled (half a second
    after run.json is written, which comes before the chunk is traced; tracing
    and compiling even the tiny chunk take a few seconds, at any XLA level):
    exit 143, never a crash in the interpreter's teardown (-11), one line
    saying how to go on, and the folder it names resumes."""
    out = tmp_path / "early"
    cmd = [sys.executable, "-m", "dsrl_jax", "train", "--out", str(out), *TINY]
    # A cache of its own: the chunk is compiled, never loaded from another test's run.
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla"))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    deadline = time.monotonic() + 300
    while not (out / "run.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=300)
    stdout = proc.stdout.read()
    assert rc == 143, (rc, stdout, proc.stderr.read())
    assert f"--resume {out} trains it from episode 0" in stdout.strip().splitlines()[-1]
    assert cli.main(["train", "--resume", str(out)]) == 0
    assert len(runner.read_metrics(out)) == 2


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_sigterm_lost_in_a_finaliser_still_stops_the_run(swallowed_sigterm, tmp_path,
                                                           capsys):
    """A SIGTERM whose exception Python swallowed (it landed in a ``__del__``,
    as it can while JAX traces) stops the run before its first chunk: exit
    143 and the way on, never a run that trains to the end and exits 0."""
    out = tmp_path / "lost"
    assert cli.main(["train", "--out", str(out), *TINY]) == 143
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert f"--resume {out} trains it from episode 0" in last
    assert not runner.recover_checkpoint(out)  # stopped before its first chunk


def test_a_held_lock_refuses_train_resume_and_force(finished, tmp_path, capsys):
    run_dir = copy_run(finished, tmp_path / "held")
    lock = runner._FolderLock(run_dir)
    try:
        one_line_exit_2(["train", "--resume", str(run_dir)], capsys, "in use")
        one_line_exit_2(["train", "--out", str(run_dir), "--force", *TINY], capsys, "in use")
    finally:
        lock.release()


def test_resume_of_a_run_stopped_before_its_first_checkpoint_starts_at_episode_0(
        finished, tmp_path, capsys):
    run_dir = tmp_path / "early"
    run_dir.mkdir()
    for name in ("config.json", "run.json"):
        (run_dir / name).write_text((finished / name).read_text())
    assert cli.main(["train", "--resume", str(run_dir)]) == 0
    ours = [[r[c] for c in runner.METRIC_COLUMNS] for r in runner.read_metrics(run_dir)]
    theirs = [[r[c] for c in runner.METRIC_COLUMNS] for r in runner.read_metrics(finished)]
    assert ours == theirs


def test_resume_of_a_finished_run_changes_nothing(finished, tmp_path, capsys):
    run_dir = copy_run(finished, tmp_path / "again")
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    assert cli.main(["train", "--resume", str(run_dir)]) == 0
    after = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    assert after == before


@pytest.mark.parametrize("flag", [["--seeds", "2"], ["--seed", "0"], ["--env", "quad"],
                                  ["--out", "x"], ["--force"], ["--episodes", "0"]])
def test_resume_refuses_flags_it_would_ignore(flag, finished, capsys):
    one_line_exit_2(["train", "--resume", str(finished), *flag], capsys, "cannot change it")


@pytest.mark.parametrize("damage, match", [
    (lambda d: (d / "config.json").write_text("{not json"), "config.json: not valid JSON"),
    (lambda d: (d / "config.json").write_text("[1, 2]"), "config.json: expected a JSON object"),
    (lambda d: (d / "config.json").write_text(json.dumps(
        {k: v for k, v in json.loads((d / "config.json").read_text()).items()
         if k != "omega_lr"})), "not a valid config"),
    (lambda d: (d / "run.json").unlink(), "run.json is missing"),
    (lambda d: (d / "run.json").write_text('{"seeds": "two", "base_seed": 0}'), "run.json"),
    (lambda d: (d / "checkpoint" / "state.msgpack").write_bytes(
        (d / "checkpoint" / "state.msgpack").read_bytes()[:100]), "unreadable or corrupt"),
    (lambda d: (d / "checkpoint" / "meta.json").write_text("garbage"), "meta.json"),
    (lambda d: (d / "metrics.csv").write_bytes(b"\xff\xfe\x00binary"), "metrics.csv"),
    (lambda d: (d / "metrics.csv").write_text(""), "metrics.csv"),
    (lambda d: (d / "metrics.csv").unlink(), "metrics.csv is missing"),
], ids=["config-garbage", "config-not-object", "config-incomplete", "run-json-missing",
        "run-json-invalid", "state-truncated", "meta-garbage", "metrics-binary", "metrics-empty",
        "metrics-missing"])
def test_damaged_run_files_give_one_line_naming_the_file(damage, match, finished, tmp_path,
                                                         capsys):
    run_dir = copy_run(finished, tmp_path / "damaged")
    (run_dir / "summary.json").unlink()  # an unfinished run: resume must read everything
    meta = json.loads((run_dir / "checkpoint" / "meta.json").read_text())
    (run_dir / "checkpoint" / "meta.json").write_text(json.dumps({**meta, "episodes_done": 1}))
    damage(run_dir)
    before = (run_dir / "metrics.csv").read_bytes() if (run_dir / "metrics.csv").exists() else None
    one_line_exit_2(["train", "--resume", str(run_dir)], capsys, match)
    if before is not None:  # a failing resume rewrites nothing
        assert (run_dir / "metrics.csv").read_bytes() == before


def test_a_checkpoint_of_another_config_is_refused(finished, tmp_path, capsys):
    run_dir = copy_run(finished, tmp_path / "wider")
    saved = json.loads((run_dir / "config.json").read_text())
    saved["ddpg"]["actor_hidden"] = [32]
    (run_dir / "config.json").write_text(json.dumps(saved))
    (run_dir / "summary.json").unlink()
    meta = json.loads((run_dir / "checkpoint" / "meta.json").read_text())
    (run_dir / "checkpoint" / "meta.json").write_text(json.dumps({**meta, "episodes_done": 1}))
    one_line_exit_2(["train", "--resume", str(run_dir)], capsys, "shapes")
    one_line_exit_2(["evaluate", "--run", str(run_dir), "--shift", "nominal"], capsys, "shapes")


@pytest.mark.parametrize("where, match", [("file", "is a file"), ("under", "which is a file")])
def test_an_out_that_cannot_be_a_folder_exits_2(where, match, tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("")
    out = f if where == "file" else f / "run"
    one_line_exit_2(["train", "--out", str(out), *TINY], capsys, match)


@pytest.mark.parametrize("override, match", [
    ("episodes=1e999", "episodes must be an integer"),
    ("env.horizon=1e999", "env.horizon must be an integer"),
    ("ddpg.actor_lr=1e999", "ddpg.actor_lr must be a finite number"),
    ("env.rho=1e999", "env.rho must be a finite number"),
    ("env.rho=nan", "env.rho"),
    ("env.goal_tolerance=nan", "env.goal_tolerance"),
    ("env.disturbance_std=(nan, 0.0, 0.0)", "env.disturbance_std"),
    ("env.action_low=(nan, -1.0, -1.0)", "env.action_low"),
    ("omega_steps=1.5", "omega_steps must be an integer"),
    ("buffer_capacity=1000000000", "GiB"),
    ("omega_objective=regret", "valid: return, slack"),
    ("omega_states=0", "omega_states"),
])
def test_bad_values_name_their_field(override, match, capsys):
    one_line_exit_2(["train", "--set", override], capsys, match)


def test_every_omega_objective_name_has_its_function():
    assert tuple(dro.OBJECTIVES) == configs.OMEGA_OBJECTIVES


@pytest.mark.parametrize("text, value", [("false", False), ("False", False), ("TRUE", True)])
def test_booleans_from_set_are_booleans(text, value):
    config = cli.build_config("dubins1", "dsrl", None, [f"omega_normalize={text}",
                                                        f"ddpg.actor_grad_through_shield={text}"])
    assert config.omega_normalize is value and config.ddpg.actor_grad_through_shield is value
    with pytest.raises(ValueError, match="True or False"):
        configs.get("dubins1").override(omega_normalize="false")


def test_compare_retrains_a_cached_run_with_another_seed_count(tmp_path, monkeypatch):
    # Only the nominal evaluation is read here (test_evaluate covers every shift).
    monkeypatch.setattr(evaluate, "SHIFTS", ("nominal",))
    cfg = cli.build_config("probe", "nominal", None, TINY_SET)
    kw = dict(modes=("nominal",), episodes_eval=1, progress=False, log=lambda _: None)
    compare.compare(cfg, tmp_path, seeds=1, **kw)
    res = compare.compare(cfg, tmp_path, seeds=2, **kw)
    assert json.loads((tmp_path / "nominal" / "run.json").read_text())["seeds"] == 2
    assert len(res["modes"]["nominal"]["eval"]["nominal"]["per_seed"]) == 2


def test_library_argument_checks():
    from dsrl_jax import ball, envs, rows
    from dsrl_jax.policy import load_policy  # noqa: F401 (seed checks below)

    with pytest.raises(ValueError, match="rho"):
        ball.project_ball(jax.numpy.ones(2), jax.numpy.zeros(2), -1.0)
    with pytest.raises(ValueError, match="rho"):
        ball.project_ball(jax.numpy.ones(2), jax.numpy.zeros(2), float("nan"))
    env = envs.make("dubins1")
    x = env.sample_initial_state(jax.random.PRNGKey(0))
    for bad in (0.0, -1.0, (1.0, -2.0)):
        with pytest.raises(ValueError, match="kappa"):
            rows.constraint_rows(env, x, np.zeros(3, np.float32), bad)


def test_a_policy_refuses_a_seed_it_does_not_have(finished):
    from dsrl_jax import load_policy

    policy = load_policy(finished)
    for bad in (-1, 1, 1.0, True):
        with pytest.raises(ValueError, match="seed"):
            policy.act_x(np.zeros(policy.env.state_size, np.float32), seed=bad)


def test_a_chunk_larger_than_memory_is_refused_before_it_runs(tmp_path, capsys, monkeypatch):
    """XLA's count of the compiled chunk's buffers against the machine's
    memory (here made 1 KiB, below any chunk's parameters): one line, exit 2,
    and no folder left behind by the refused run."""
    monkeypatch.setattr(runner, "_physical_memory", lambda: 1024)
    out = tmp_path / "big"
    one_line_exit_2(["train", "--out", str(out), *TINY], capsys, "GiB")
    assert not out.exists()


@pytest.mark.slow  # two fresh interpreters outside the test cache
def test_a_second_cli_run_loads_its_compiled_chunk_from_the_cache(tmp_path):
    """The command line's persistent compilation cache ($DSRL_JAX_CACHE): the
    first run fills it, the second loads the same executable from its chunk
    store without tracing, and so gives the same numbers."""
    cache = tmp_path / "xla"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env[xla_cache.ENV_VAR] = str(cache)
    rows = []
    for name in ("first", "second"):
        cmd = [sys.executable, "-m", "dsrl_jax", "train", "--out", str(tmp_path / name), *TINY]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        assert any(cache.iterdir())
        rows.append([[r[c] for c in runner.METRIC_COLUMNS if c != "steps_per_s"]
                     for r in runner.read_metrics(tmp_path / name)])
        loaded = json.loads((tmp_path / name / "summary.json").read_text())["chunks_loaded"]
        assert loaded == (name == "second")  # the chunk_store's executable, not a new trace
    assert rows[0] == rows[1]


def test_the_cache_is_off_or_left_to_jax_when_asked(tmp_path):
    # On by default, in the user's cache folder, one subfolder per CPU.
    want = tmp_path / "dsrl_jax" / "xla" / machine.cpu_key()
    assert xla_cache.default_folder({"XDG_CACHE_HOME": str(tmp_path)}) == want
    assert xla_cache.default_folder({}).parts[-4:-1] == (".cache", "dsrl_jax", "xla")
    assert xla_cache.enable({xla_cache.ENV_VAR: "off"}) is None
    for word in ("0", "false", "No", "OFF"):  # never a folder named "0" in the working dir
        assert xla_cache.enable({xla_cache.ENV_VAR: word}) is None
    theirs = str(tmp_path / "theirs")
    assert str(xla_cache.enable({"JAX_COMPILATION_CACHE_DIR": theirs})) == theirs
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert xla_cache.enable({xla_cache.ENV_VAR: str(blocker / "sub")}) is None
    assert xla_cache.enable({"XDG_CACHE_HOME": str(blocker)}) is None  # unwritable default
