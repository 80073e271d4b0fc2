"""Hyperparameter grids in one compiled program: traced hyperparameters give the
numbers of constants, a grid compiles once and gives each point the numbers of
its own run, its folders are ordinary runs, and bad grids exit 2."""

import json

import jax
import numpy as np
import pytest

from dsrl_jax import configs, hyper, load_policy, train
from dsrl_jax.experiment import cli, grid, records, runner

SEEDS = 2
GRID = {"rho": (0.2, 0.4), "kappa": (0.5, 1.0)}


def _config(tiny):
    return tiny("dsrl", episodes=2, omega_objective="slack")


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


@pytest.fixture(scope="module")
def alone(tiny):
    """``make_train`` of the grid's config, jitted and vmapped over seeds with a
    ``Hyper`` beside the keys; its traces counted."""
    cfg, traces = _config(tiny), []
    run = train.make_train(cfg)

    def once(key, h):
        traces.append(1)
        return run(key, h)

    return cfg, jax.jit(jax.vmap(once)), traces


def _hypers(cfg, **dotted):
    return jax.tree.map(lambda x: np.stack([x] * SEEDS),
                        hyper.from_config(cfg.override(**dotted) if dotted else cfg))


@pytest.fixture(scope="module")
def swept(tiny, tmp_path_factory, monkeypatch_module):
    """A 2 x 2 grid x 2 seeds of the tiny dsrl config through the runner, its
    traced chunks counted."""
    cfg = _config(tiny)
    traces = []
    make = train.make_train_fns

    def counting(config):
        fns = make(config)

        def run_chunk(state, first, num_episodes):
            traces.append(num_episodes)
            return fns.run_chunk(state, first, num_episodes)

        return fns._replace(run_chunk=run_chunk)

    monkeypatch_module.setattr(train, "make_train_fns", counting)
    out = tmp_path_factory.mktemp("grid") / "sweep"
    result = grid.run(cfg, GRID, out, seeds=SEEDS, shifts=("nominal", "adversarial"),
                      eval_episodes=2, progress=False, log=lambda *_: None)
    monkeypatch_module.undo()
    return cfg, out, result, traces


@pytest.mark.slow  # two whole-training compiles
def test_traced_hyperparameters_give_the_numbers_of_the_config(alone):
    """The config's values passed as data (``Hyper``) train to the same bits as
    the plain ``train(key)``, which reads them from the config."""
    cfg, fn, _ = alone
    keys = runner.seed_keys(0, SEEDS)
    plain = jax.jit(jax.vmap(train.make_train(cfg)))(keys)
    for x, y in zip(jax.tree.leaves(plain), jax.tree.leaves(fn(keys, _hypers(cfg))),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_hyperparameter_changes_the_run_without_a_new_program(alone):
    """Another rho through the same jitted function: the ball's radius bounds
    the learned omega, and there is no second trace."""
    cfg, fn, traces = alone
    keys = runner.seed_keys(0, SEEDS)
    small = np.asarray(fn(keys, _hypers(cfg, **{"env.rho": 0.05}))[1]["omega_dist"])
    large = np.asarray(fn(keys, _hypers(cfg, **{"env.rho": 0.5}))[1]["omega_dist"])
    assert len(traces) == 1
    assert np.all(small <= 0.05 + 1e-6) and np.any(large > 0.05 + 1e-3)


def test_a_grid_compiles_its_chunk_once(swept):
    cfg, _, _, traces = swept
    assert traces == [cfg.chunk_episodes], traces


def test_each_point_gets_the_numbers_of_its_own_run(swept, alone):
    """Point (rho 0.4, kappa 0.5) of the grid against ``make_train`` of its
    config on the same seeds: the grid axis is a batch axis, each run's
    arithmetic its own (to float32 rounding: the runner's init and chunk are
    two programs, ``train`` one)."""
    _, out, result, _ = swept
    cfg, fn, _ = alone
    point = result["points"][2]
    assert point["values"] == {"rho": 0.4, "kappa": 0.5}
    want = jax.device_get(fn(runner.seed_keys(0, SEEDS),
                             _hypers(cfg, **{"env.rho": 0.4, "env.kappa": 0.5}))[1])
    got = records.read_metrics(out / grid.POINTS_DIR / point["name"])
    assert len(got) == SEEDS * cfg.episodes
    for row in got:
        s, e = int(row["seed"]), int(row["episode"])
        for col in ("return", "min_h", "omega_dist", "critic_loss", "actor_loss"):
            np.testing.assert_allclose(row[col], want[col][s, e], rtol=1e-5, atol=1e-6,
                                       err_msg=col)


def test_point_folders_are_runs_with_their_own_config(swept):
    cfg, out, result, _ = swept
    assert len(result["points"]) == 4
    for point in result["points"]:
        folder = out / grid.POINTS_DIR / point["name"]
        policy = load_policy(folder)
        assert policy.num_seeds == SEEDS
        assert policy.config.rho == point["values"]["rho"]
        assert policy.config.kappa == point["values"]["kappa"]
        assert policy.config.episodes == cfg.episodes
        omega = np.asarray(policy.omega)
        assert np.all(np.linalg.norm(omega, axis=1) <= point["values"]["rho"] + 1e-6)
        for shift in ("nominal", "adversarial"):
            assert (folder / f"eval-{shift}.json").exists()
        assert json.loads((folder / "summary.json").read_text())["seeds"] == SEEDS
    for name in ("sweep.json", "sweep.md", "sweep.png", grid.GRID_FILE):
        assert (out / name).exists()
    table = (out / "sweep.md").read_text()
    assert table.count("\n| 0.") == 4  # one row per point


def test_resuming_a_finished_grid_rewrites_the_same_points(swept):
    cfg, out, result, _ = swept
    again = grid.run(None, None, out, resume=True, shifts=("nominal", "adversarial"),
                     eval_episodes=2, progress=False, log=lambda *_: None)
    assert [p["values"] for p in again["points"]] == [p["values"] for p in result["points"]]
    assert [p["eval"] for p in again["points"]] == [p["eval"] for p in result["points"]]


def test_train_resume_of_a_grid_folder_points_to_sweep(swept, capsys):
    _, out, _, _ = swept
    assert cli.main(["train", "--resume", str(out / grid.TRAIN_DIR)]) == 2
    assert "sweep --resume" in capsys.readouterr().err


def test_grid_resume_of_a_folder_without_a_grid_is_refused(swept, capsys):
    # --grid on a plain run folder would start a new sweep and drop --resume.
    _, out, _, _ = swept
    before = sorted(p.name for p in (out / grid.TRAIN_DIR).iterdir())
    code = cli.main(["sweep", "--resume", str(out / grid.TRAIN_DIR), "--grid", "rho=0.1"])
    err = capsys.readouterr().err
    assert code == 2 and "is not a grid sweep" in err and err.count("\n") == 1, err
    assert sorted(p.name for p in (out / grid.TRAIN_DIR).iterdir()) == before


@pytest.mark.parametrize("args,match", [
    (["--grid"], "at least one NAME"),
    (["--grid", "rho"], "must look like NAME=V1,V2"),
    (["--grid", "gamma=0.9"], "unknown grid name 'gamma'"),
    (["--grid", "rho=0.1,x"], "grid value 'x' of rho is not a number"),
    (["--grid", "rho=0.1,nan"], "not finite"),
    (["--grid", "rho=0.1,0.1"], "repeat"),
    (["--grid", "rho=0.1", "rho=0.2"], "given twice"),
    (["--grid", "rho=-0.1,0.2"], "grid point rho=-0.1: rho"),
    (["--grid", "omega_lr=0,0.1"], "omega_lr"),
    (["--grid", "rho=0.1", "--shifts", "sideways"], "unknown --shifts sideways"),
    (["--grid", "rho=0.1", "--eval-episodes", "0"], "--eval-episodes must be >= 1"),
    (["--shifts", "nominal"], "apply to a --grid sweep only"),
])
def test_bad_grid_input_exits_2_with_one_line(args, match, capsys, tmp_path):
    code = cli.main(["sweep", "--env", "dubins1", "--out", str(tmp_path / "g"), *args])
    err = capsys.readouterr().err
    assert code == 2 and match in err and err.count("\n") == 1, err
    assert not (tmp_path / "g").exists()


def test_a_pair_gain_env_takes_a_swept_kappa_on_both_gains():
    cfg = configs.get("dubins2")
    (_, point), = grid.points(cfg, {"kappa": (2.0,)})
    assert point.kappa == (2.0, 2.0)
