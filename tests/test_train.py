"""The training engine: determinism, seeds, no retracing, scan vs Python loop,
resume, divergence, sharding, and the CLI's handling of bad input."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, dro, train
from dsrl_jax import shield as shield_lib
from dsrl_jax.buffer import Transition, buffer_add_batch
from dsrl_jax.experiment import cli, records, runner


# The ambiguity set's mask acts on the ascent's gradient whatever the objective:
# the omega tests here use ``slack`` (the cheaper one to compile; the probe's
# tests train ``return``).
@pytest.fixture(scope="module")
def sweep_result(tiny):
    """One seed sweep through ``make_train`` for the tests of its numbers: dsrl
    with the ambiguity set on w_y alone, heading at the disc from near it, so
    the shield acts and the ascent moves omega."""
    cfg = tiny("dsrl", omega_steps=2, omega_objective="slack",
               **{"env.ambiguity_dims": (1,), "env.shift_dims": (1,),
                  "env.start": (0.8, 0.8, 0.785)})
    fn = jax.jit(jax.vmap(train.make_train(cfg)))
    keys = runner.seed_keys(0, 2)
    return cfg, fn, keys, fn(keys)


def test_learned_omega_stays_in_the_ambiguity_dims(sweep_result):
    cfg, _, _, (_, metrics) = sweep_result
    omega = np.asarray(metrics["omega"])  # (seeds, episodes, 3); the prior mean is 0
    assert np.all(omega[..., [0, 2]] == 0.0)
    assert np.all(np.abs(omega[..., 1]) <= cfg.rho + 1e-6)
    assert np.all(np.abs(omega[..., 1]) > 0)
    assert np.any(np.diff(omega[..., 1], axis=1) != 0)  # the ascent moved it, along w_y


def test_omega_ascent_moves_when_the_ball_leaves_the_forces_out():
    """dubins2 with the ambiguity set on the position drift only: the forces of
    omega stay at the prior mean 0, where the rows' gradient must be finite,
    and the ascent moves the drift. ``dro``'s own episode update, as training
    calls it, on replay states of cars heading into the disc at 0.5 m/s from
    0.1-0.3 m off its edge (where the sampled rows bind)."""
    cfg = configs.get("dubins2").override(
        shield="dsrl", omega_steps=2, omega_objective="slack", omega_states=64,
        buffer_capacity=64, **{"env.ambiguity_dims": (0, 1), "env.rho": 0.2,
                               "env.shift_dims": (0, 1), "ddpg.actor_hidden": (16,),
                               "ddpg.critic_hidden": (16,)})
    env = cfg.make_env()
    state = train.make_train_fns(cfg).init(jax.random.PRNGKey(0))
    (cx, cy, radius), = env.config.obstacles
    angle = jnp.linspace(0.0, 2 * jnp.pi, 64, endpoint=False)
    gap = radius + jnp.linspace(0.1, 0.3, 64)
    xs = jnp.stack([cx + gap * jnp.cos(angle), cy + gap * jnp.sin(angle),
                    angle + jnp.pi, -0.5 * jnp.cos(angle), -0.5 * jnp.sin(angle),
                    jnp.zeros(64)], axis=1).astype(jnp.float32)
    obs = jax.vmap(env.observation)(xs)
    zeros = jnp.zeros((64, env.action_size))
    batch = Transition(obs=obs, x=xs, action=zeros, action_rect=zeros, reward=jnp.zeros(64),
                       next_obs=obs, next_x=xs, done=jnp.zeros(64), omega0=jnp.zeros_like(xs))
    buffer = buffer_add_batch(state.buffer, batch)
    update = jax.jit(dro.make_worst_case(cfg, env).update)
    omega, key = state.omega, jax.random.PRNGKey(1)
    path = [omega]
    for _ in range(3):
        key, sub = jax.random.split(key)
        omega, loss = update(omega, state.learner, buffer, sub)
        path.append(omega)
    path = np.asarray(path)
    assert np.all(np.isfinite(path)) and np.all(path[:, 2:] == 0.0)
    assert float(loss) > 0  # the shield acts on these states
    assert np.abs(np.diff(path[:, :2], axis=0)).sum() > 0  # it moved
    assert np.all(np.linalg.norm(path[:, :2], axis=1) <= cfg.rho + 1e-6)


def test_same_key_same_numbers_bitwise(sweep_result):
    _, fn, keys, (state, metrics) = sweep_result
    state2, metrics2 = fn(keys)
    for a, b in zip(jax.tree.leaves((state, metrics)), jax.tree.leaves((state2, metrics2)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_seeds_differ_in_weights_and_exploration(sweep_result):
    cfg, _, keys, (state, metrics) = sweep_result
    fns = train.make_train_fns(cfg)
    init = jax.jit(jax.vmap(fns.init))(keys)
    kernels = [k for k in jax.tree.leaves(init.learner.actor_params) if k.ndim == 3]
    assert kernels and all(not np.allclose(k[0], k[1]) for k in kernels)
    assert not np.allclose(metrics["return"][0], metrics["return"][1])
    actions = state.buffer.data.action
    assert not np.allclose(actions[0, :20], actions[1, :20])


def test_metrics_shapes_and_finite(sweep_result):
    cfg, _, _, (state, metrics) = sweep_result
    assert metrics["return"].shape == (2, cfg.episodes)
    assert metrics["omega"].shape == (2, cfg.episodes, 3)
    assert np.all(metrics["finite"])
    assert int(state.buffer.size[0]) == cfg.episodes * cfg.env_config.horizon


def test_no_retracing_between_chunks(tiny):
    cfg = tiny()
    fns = train.make_train_fns(cfg)
    traces = []

    # Jitted as the runner jits its chunks, so the two share one executable.
    def run_chunk(state, first, num_episodes):
        traces.append(1)
        return fns.run_chunk(state, first, num_episodes)

    run = jax.jit(jax.vmap(run_chunk, in_axes=(0, None, None)), static_argnums=2)
    state = jax.jit(jax.vmap(fns.init))(runner.seed_keys(1, 2))
    for first in (0, 2, 4):
        state, _ = run(state, jnp.int32(first), 2)
    assert len(traces) == 1


def test_scan_episode_matches_python_loop(tiny):
    """During warm-up the episode is uniform actions -> shield -> env.step."""
    cfg = tiny()  # 30 warm-up steps: the first episode's 20 steps are all warm-up
    fns = train.make_train_fns(cfg)
    env = fns.env
    # The chunk as the runner compiles it (one executable with the runs below);
    # seed 0's first episode against the loop.
    states = jax.jit(jax.vmap(fns.init))(runner.seed_keys(3, 2))
    run = jax.jit(jax.vmap(fns.run_chunk, in_axes=(0, None, None)), static_argnums=2)
    state1, _ = run(states, jnp.int32(0), 2)
    state0 = jax.tree.map(lambda leaf: leaf[0], states)

    _, k_reset, k_steps, _, _ = jax.random.split(state0.key, 5)
    es = env.reset(k_reset)
    omega0 = es.info["disturbance"]
    lo, hi = env.action_low, env.action_high

    @jax.jit
    def step(es, k):  # one step of the loop, compiled alone
        _, k_rand, _ = jax.random.split(k, 3)
        a = jax.random.uniform(k_rand, (3,), minval=lo, maxval=hi)
        a_r, _ = shield_lib.rectify(a, es.pipeline_state, state0.omega, env, fns.shield_params)
        return a, a_r, env.step(es, a_r)

    for t, k in enumerate(jax.random.split(k_steps, env.horizon)):
        a, a_r, nxt = step(es, k)
        stored = jax.tree.map(lambda leaf, t=t: leaf[0, t], state1.buffer.data)
        np.testing.assert_allclose(stored.x, es.pipeline_state, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(stored.action, a, rtol=1e-6)
        np.testing.assert_allclose(stored.action_rect, a_r, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(stored.reward, nxt.reward, rtol=1e-5)
        np.testing.assert_allclose(stored.next_x, nxt.pipeline_state, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(stored.omega0, omega0)
        es = nxt


@pytest.fixture(scope="module")
def uninterrupted(tiny, tmp_path_factory):
    """A run trained without a stop: what every interrupted run below resumes to."""
    cfg = tiny(episodes=6)
    full = tmp_path_factory.mktemp("runs") / "full"
    runner.run(cfg, full, seeds=2, progress=False)
    return cfg, full


def test_resume_reproduces_uninterrupted_run(uninterrupted, tmp_path, monkeypatch):
    cfg, full = uninterrupted
    cut = tmp_path / "cut"
    real_save = runner._save_checkpoint
    calls = []

    def save_then_interrupt(*args, **kw):
        real_save(*args, **kw)
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_save_checkpoint", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):  # a checkpoint after every chunk
        runner.run(cfg, cut, seeds=2, progress=False, log=lambda *_: None,
                   checkpoint_seconds=0)
    meta = json.loads((cut / "checkpoint" / "meta.json").read_text())
    assert meta["episodes_done"] == 2
    monkeypatch.setattr(runner, "_save_checkpoint", real_save)
    runner.run(None, cut, resume=True, progress=False)

    a = (full / "checkpoint" / "state.msgpack").read_bytes()
    b = (cut / "checkpoint" / "state.msgpack").read_bytes()
    assert a == b
    cols = [c for c in runner.METRIC_COLUMNS]
    ra, rb = runner.read_metrics(full), runner.read_metrics(cut)
    assert [[r[c] for c in cols] for r in ra] == [[r[c] for c in cols] for r in rb]
    for name in ("config.json", "summary.json", "learning_curve.png", "metrics.csv"):
        assert (cut / name).exists()


def test_an_interrupt_saves_the_last_chunk_that_no_timed_checkpoint_kept(uninterrupted,
                                                                           tmp_path,
                                                                           monkeypatch):
    """Checkpoints at most every ``checkpoint_seconds`` (here never during the
    loop): Ctrl-C after the second chunk saves that chunk's state, the rows
    past it are dropped on resume, and the resumed run ends where an
    uninterrupted one does."""
    cfg, full = uninterrupted
    cut = tmp_path / "cut"
    saves = []
    real_save = runner._save_checkpoint

    def counted(*args, **kw):
        saves.append(args[2])
        real_save(*args, **kw)

    def stop_after_second_chunk(done, metrics):
        if done == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_save_checkpoint", counted)
    with pytest.raises(KeyboardInterrupt):
        runner.run(cfg, cut, seeds=2, progress=False, log=lambda *_: None,
                   progress_fn=stop_after_second_chunk, checkpoint_seconds=float("inf"))
    monkeypatch.setattr(runner, "_save_checkpoint", real_save)
    assert saves == [4]  # nothing during the loop, the last chunk on the interrupt
    runner.run(None, cut, resume=True, progress=False)
    assert (full / "checkpoint" / "state.msgpack").read_bytes() == \
        (cut / "checkpoint" / "state.msgpack").read_bytes()
    cols = list(runner.METRIC_COLUMNS)
    assert [[r[c] for c in cols] for r in runner.read_metrics(full)] == \
        [[r[c] for c in cols] for r in runner.read_metrics(cut)]


def test_a_save_cut_between_its_renames_resumes_from_the_newer_checkpoint(uninterrupted,
                                                                          tmp_path,
                                                                          monkeypatch):
    """A process killed after the old checkpoint is moved aside and before the
    new one takes its name (no handler runs: SIGKILL, power loss) leaves no
    ``checkpoint``; resuming restores the new one (its chunk's metrics are
    already written) and ends where an uninterrupted run ends."""
    cfg, full = uninterrupted
    cut = tmp_path / "cut"
    real_replace = runner.os.replace
    calls = []

    class Killed(BaseException):
        """Not a KeyboardInterrupt: the runner's save-on-interrupt does not run."""

    def replace_then_die(src, dst):
        if Path(src).name == "checkpoint.tmp":
            calls.append(src)
            if len(calls) == 2:  # the second save, after checkpoint -> checkpoint.old
                raise Killed
        return real_replace(src, dst)

    monkeypatch.setattr(runner.os, "replace", replace_then_die)
    with pytest.raises(Killed):
        runner.run(cfg, cut, seeds=2, progress=False, log=lambda *_: None,
                   checkpoint_seconds=0)
    monkeypatch.setattr(runner.os, "replace", real_replace)
    assert not (cut / "checkpoint").exists()
    assert (cut / "checkpoint.tmp" / "meta.json").exists() and (cut / "checkpoint.old").exists()
    with pytest.raises(runner.RunError, match="exists"):  # not silently overwritten
        runner.run(cfg, cut, seeds=2, progress=False)
    runner.run(None, cut, resume=True, progress=False)
    assert (full / "checkpoint" / "state.msgpack").read_bytes() == \
        (cut / "checkpoint" / "state.msgpack").read_bytes()
    assert not (cut / "checkpoint.tmp").exists() and not (cut / "checkpoint.old").exists()
    cols = list(runner.METRIC_COLUMNS)
    assert [[r[c] for c in cols] for r in runner.read_metrics(full)] == \
        [[r[c] for c in cols] for r in runner.read_metrics(cut)]


def test_truncated_metrics_drop_a_line_cut_short_and_the_unsaved_chunk(tmp_path):
    header = "episode,seed,return,steps_per_s"
    lines = [header, "0,0,-1.5,10.0", "0,1,-2.5,10.0", "1,0,-1.0,10.0", "1,1,-2.0,10.0",
             "2,0,-0.5,10.0", "1"]  # episode 2 was not checkpointed; "1" is a cut line
    (tmp_path / "metrics.csv").write_text("\n".join(lines))
    records.truncate_metrics(tmp_path, episodes_done=2)
    rows = runner.read_metrics(tmp_path)
    assert [(r["episode"], r["seed"]) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert not (tmp_path / "metrics.csv.tmp").exists()


def test_existing_folder_refused_unless_forced(tiny, tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("keep")
    with pytest.raises(runner.RunError, match="--resume"):
        runner.run(tiny(), tmp_path / "x", seeds=1, progress=False)
    with pytest.raises(runner.RunError, match="no config.json"):
        runner.run(None, tmp_path / "x", resume=True, progress=False)


def test_force_never_deletes_a_folder_that_is_not_a_run(tiny, tmp_path):
    """--force replaces only a run folder: a user's files are refused, kept."""
    target = tmp_path / "x"
    (target / "sub").mkdir(parents=True)
    (target / "notes.tex").write_text("mine")
    (target / "sub" / "data.csv").write_text("1,2")
    with pytest.raises(runner.RunError, match="not part of a run.*notes.tex"):
        runner.run(tiny(), target, seeds=1, force=True, progress=False)
    assert (target / "notes.tex").read_text() == "mine"
    assert (target / "sub" / "data.csv").read_text() == "1,2"


def test_force_keeps_the_old_run_until_the_new_one_has_a_checkpoint(tiny, tmp_path, monkeypatch):
    run_dir = tmp_path / "r"  # 2 seeds, as the runs above: the same compiled chunk
    runner.run(tiny(episodes=2), run_dir, seeds=2, progress=False)
    old_state = (run_dir / "checkpoint" / "state.msgpack").read_bytes()
    real_save = runner._save_checkpoint

    def interrupted_save(*args, **kwargs):
        raise KeyboardInterrupt

    # Interrupted before the new run's first checkpoint: the old run is back, whole.
    monkeypatch.setattr(runner, "_save_checkpoint", interrupted_save)
    logs = []
    with pytest.raises(KeyboardInterrupt):
        runner.run(tiny(episodes=4), run_dir, seeds=2, force=True, progress=False,
                   log=logs.append)
    assert (run_dir / "checkpoint" / "state.msgpack").read_bytes() == old_state
    assert json.loads((run_dir / "config.json").read_text())["episodes"] == 2
    assert "replaced run is back" in logs[-1]
    assert not list(tmp_path.glob(".r.replaced-*"))
    # Once the new run saves, the old one is gone and nothing is left aside.
    monkeypatch.setattr(runner, "_save_checkpoint", real_save)
    runner.run(tiny(episodes=4), run_dir, seeds=2, force=True, progress=False)
    assert json.loads((run_dir / "config.json").read_text())["episodes"] == 4
    assert not list(tmp_path.glob(".r.replaced-*"))


def test_divergence_stops_with_seed_and_episode(tiny, tmp_path):
    cfg = tiny(episodes=4)
    cfg = dataclasses.replace(cfg, ddpg=dataclasses.replace(cfg.ddpg, critic_lr=1e30,
                                                            actor_lr=1e30))
    with pytest.raises(runner.TrainingDiverged, match=r"seed \d+ at episode \d+"):
        runner.run(cfg, tmp_path / "nan", seeds=2, progress=False)


@pytest.mark.slow  # two fresh interpreters with forced host devices, each compiling
def test_sharded_seeds_match_one_device(tiny, tmp_path):
    script = textwrap.dedent(f"""
        import json, sys, jax, numpy as np
        sys.path.insert(0, {os.getcwd()!r})
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from conftest import tiny_config as tiny
        from dsrl_jax.experiment import runner
        s = runner.run(tiny(episodes=2), sys.argv[1], seeds=4, progress=False)
        print(json.dumps({{"devices": jax.device_count(), "ret": s["train_return"]["per_seed"]}}))
    """)
    out = {}
    for devices in (1, 4):
        flags = (f"{os.environ.get('XLA_FLAGS', '')} "
                 f"--xla_force_host_platform_device_count={devices}")
        env = dict(os.environ, XLA_FLAGS=flags.strip())
        res = subprocess.run([sys.executable, "-c", script, str(tmp_path / f"d{devices}")],
                             env=env, capture_output=True, text=True, check=True)
        out[devices] = json.loads(res.stdout.strip().splitlines()[-1])
    assert out[4]["devices"] == 4 and out[1]["devices"] == 1
    np.testing.assert_allclose(out[1]["ret"], out[4]["ret"], rtol=1e-5)


# ---------------------------------------------------------------- CLI bad input
@pytest.mark.parametrize(
    "argv, match",
    [
        (["train", "--env", "cartpole"], "valid: dubins1, dubins2, quad, quad2"),
        (["train", "--shield", "magic"], "valid: none, nominal, dsrl, robust"),
        (["train", "--set", "ddpg.actor_lr=-1"], "actor_lr"),
        (["train", "--set", "nonsense=3"], "unknown config field"),
        (["train", "--set", "episodes"], "field=value"),
        (["train", "--set", "env.dt=0"], "dt must be"),
        (["train", "--set", "omega_lr=-0.1"], "omega_lr"),
        (["train", "--resume", "runs/x", "--set", "episodes=9"], "--resume continues"),
        (["train", "--resume", "runs/x", "--shield", "dsrl"], "--shield cannot change"),
        (["train", "--checkpoint-every", "-1"], "--checkpoint-every must be >= 0"),
        (["sweep", "--checkpoint-every", "nan"], "--checkpoint-every must be >= 0"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(argv, match, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_cli_refuses_existing_out(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "x").write_text("")
    assert cli.main(["train", "--out", str(tmp_path / "run"), "--episodes", "2"]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["--set", "episodes=7", "--set", "env.dt=0.1", "--set", "ddpg.gamma=0.9"],
    ["--set", "episodes=7", "env.dt=0.1", "ddpg.gamma=0.9"],
])
def test_cli_overrides_accumulate(argv):
    """Repeated --set flags add up; none replaces an earlier one."""
    args = cli.parser().parse_args(["train", "--env", "quad", *argv])
    config = cli.build_config(args.env, args.shield, args.episodes, args.set)
    assert (config.episodes, config.env_config.dt, config.ddpg.gamma) == (7, 0.1, 0.9)


def test_summary_counts_violations_over_the_whole_run(tiny, tmp_path):
    """The final window hides early violations; ``whole_run`` must not."""
    cfg = tiny(episodes=20)
    n = cfg.make_env().state_size
    cols = ["episode", "seed", "return", "min_h", "violations", "eval_return", "eval_min_h",
            "eval_violation_rate", "eval_success_rate", "steps_per_s"] + \
        [f"omega_{i}" for i in range(n)]
    lines = [",".join(cols)]
    for episode in range(20):
        for seed in range(2):
            early_violation = seed == 1 and episode in (2, 5)
            min_h = -0.25 if early_violation else 0.5
            eval_min_h = -0.125 if (seed == 0 and episode == 3) else 0.5
            row = [episode, seed, -10.0, min_h, 3.0 if early_violation else 0.0, -9.0,
                   eval_min_h, 1.0 if eval_min_h < 0 else 0.0, 1.0, 100.0] + [0.0] * n
            lines.append(",".join(str(v) for v in row))
    (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
    summary = runner.summarise(tmp_path, cfg, seeds=2, compile_seconds=0.0, train_seconds=0.0)
    # The final window (last 5 episodes) saw no violation at all ...
    assert summary["train_violations_per_episode"]["per_seed"] == [0.0, 0.0]
    assert summary["violation_rate"]["per_seed"] == [0.0, 0.0]
    # ... the whole run did.
    whole = summary["whole_run"]
    assert whole["train_violating_episodes"] == [0, 2]
    assert whole["eval_violating_episodes"] == [1, 0]
    assert whole["train_min_h"] == [0.5, -0.25]
    assert whole["eval_min_h"] == [-0.125, 0.5]
    assert summary["train_violation_steps_total"] == 6.0
    # Per-seed numbers repeat on one host only, so the summary names it.
    from dsrl_jax.experiment.machine import describe

    assert summary["machine"] == describe()


def test_train_shift_draws_each_episode_a_mean_shift_from_the_ball(tiny):
    """With the prior's spread at 0, a training episode's disturbance is its
    shift alone: one per episode (constant over its steps), of norm at most
    rho, on the env's shift_dims only, and not the same twice."""
    cfg = tiny("nominal", episodes=4, train_shift=1.0,
               **{"env.disturbance_std": (0.0, 0.0, 0.0)})
    state, _ = jax.jit(train.make_train(cfg))(jax.random.PRNGKey(3))
    size = int(state.buffer.size)
    w = np.asarray(state.buffer.data.omega0[:size]).reshape(4, cfg.env_config.horizon, 3)
    assert np.all(w == w[:, :1])  # held over each episode
    per_episode = w[:, 0]
    assert np.all(per_episode[:, 2] == 0.0)  # heading rate: not a shift dim
    norms = np.linalg.norm(per_episode, axis=1)
    assert np.all(norms <= cfg.rho * (1 + 1e-6)) and np.all(norms > 0)
    assert len(np.unique(per_episode[:, 0])) == 4


def test_train_shift_must_be_a_finite_share_of_rho(tiny):
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="train_shift"):
            tiny(train_shift=bad)
