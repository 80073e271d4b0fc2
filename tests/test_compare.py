"""What a comparison trains: its modes and their configs, and its command line."""

import pytest

from dsrl_jax import configs, shield
from dsrl_jax.configs import OMEGA_OBJECTIVES
from dsrl_jax.experiment import cli, compare


def test_every_shield_mode_and_every_omega_objective_is_a_compared_mode():
    """dsrl once per objective, the paper's `return` under its own name, and
    each mode's run config says which shield and objective it trained with."""
    base = configs.get("dubins1")
    want = {m for m in shield.MODES if m != "dsrl"} | {"dsrl"} | {
        f"dsrl-{o}" for o in OMEGA_OBJECTIVES if o != "return"}
    assert set(compare.MODES) == want
    for objective in OMEGA_OBJECTIVES:
        name = "dsrl" if objective == "return" else f"dsrl-{objective}"
        cfg = compare.mode_config(base, name)
        assert (cfg.shield, cfg.omega_objective) == ("dsrl", objective)
    assert compare.mode_config(base, "robust").shield == "robust"
    with pytest.raises(ValueError, match="unknown mode"):
        compare.mode_config(base, "dsrl-foo")


def test_pending_trainings_names_one_folder_per_requested_mode(tmp_path):
    cfg = configs.get("probe")
    pending = compare.pending_trainings(cfg, tmp_path, seeds=1, modes=("nominal", "dsrl-slack"),
                                        log=lambda _: None)
    assert [p.run_dir.name for p in pending] == ["nominal", "dsrl-slack"]
    assert pending[1].config.omega_objective == "slack"


@pytest.mark.parametrize("modes", ["dsrl-foo", "", "nominal,bogus"])
def test_compare_refuses_an_unknown_mode_in_one_line(tmp_path, capsys, modes):
    assert cli.main(["compare", "--out", str(tmp_path / "c"), "--modes", modes]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--modes" in err
    assert not (tmp_path / "c").exists()


def test_deployed_modes_are_every_shielded_trained_mode_behind_robust():
    """No deployed mode for `none` (nothing to shield) or `robust` (already behind it)."""
    assert set(compare.deployed_modes()) == {"nominal+robust", "dsrl+robust",
                                             "dsrl-slack+robust", "dsrl-critic+robust",
                                             "dsrl-margin+robust"}
    assert compare.deployed_modes(("dsrl-slack",)) == {"dsrl-slack+robust": "dsrl-slack"}
    assert compare.deployed_modes(("none", "robust")) == {}


@pytest.fixture(scope="module")
def tiny_comparison(tmp_path_factory):
    """A one-seed nominal comparison on the probe, evaluated without a shift."""
    from dsrl_jax import evaluate

    saved, evaluate.SHIFTS = evaluate.SHIFTS, ("nominal",)
    try:
        folder = tmp_path_factory.mktemp("comparison")
        cfg = cli.build_config("probe", "nominal", None,
                               ["episodes=2", "chunk_episodes=2", "warmup_steps=30",
                                "buffer_capacity=500", "env.horizon=20", "ddpg.batch_size=16",
                                "ddpg.actor_hidden=(16,)", "ddpg.critic_hidden=(16,)"])
        res = compare.compare(cfg, folder, seeds=1, modes=("nominal",), episodes_eval=4,
                              progress=False, log=lambda _: None)
    finally:
        evaluate.SHIFTS = saved
    return folder, res


def test_a_deployed_mode_is_its_trained_policy_evaluated_behind_robust(tiny_comparison):
    """The comparison's deployed row is what evaluating the trained actors behind
    the robust shield gives, and it reuses the trained mode's training summary."""
    from dsrl_jax import evaluate
    from dsrl_jax.policy import load_policy

    folder, res = tiny_comparison
    assert set(res["modes"]) == {"nominal", "nominal+robust"}
    entry = res["modes"]["nominal+robust"]
    assert compare.is_deployed(entry) and not compare.is_deployed(res["modes"]["nominal"])
    assert entry["deployed"] == {"trained_as": "nominal", "shield": "robust"}
    assert entry["train"] == res["modes"]["nominal"]["train"]
    behind = evaluate.evaluate(load_policy(folder / "nominal").with_shield("robust"),
                               "nominal", 4)
    assert entry["eval"]["nominal"]["per_seed"] == behind["per_seed"]
    assert entry["eval"]["nominal"]["shield"] == "robust"
    assert res["modes"]["nominal"]["eval"]["nominal"]["shield"] == "nominal"
    assert (folder / "nominal" / "eval-nominal-robust-shield.json").exists()


def test_the_runs_table_counts_a_deployed_modes_training_once(tiny_comparison):
    import json

    from experiments import make_table

    folder, _ = tiny_comparison
    stored = json.loads((folder / "comparison.json").read_text())
    for mode in stored["modes"].values():  # ten minutes of training, read from both rows
        mode["train"]["train_seconds"] = 600.0
    runs_row = next(line for line in make_table.full([stored]).splitlines()
                    if line.startswith("| probe | 1 |"))
    assert runs_row.endswith("| 10 |")


def test_the_goal_miss_replay_is_the_evaluations_episodes(tiny_comparison):
    """Its success rate is the evaluation's on the same policy and shield, and an
    episode counts as a miss exactly when it never came within the tolerance."""
    from dsrl_jax.policy import load_policy
    from experiments import diagnose_goal_miss

    folder, res = tiny_comparison
    policy = load_policy(folder / "nominal").with_shield("robust")
    seed0 = diagnose_goal_miss.seed_misses(policy, 0, 4)
    want = res["modes"]["nominal+robust"]["eval"]["nominal"]["per_seed"][0]["success_rate"]
    assert seed0["success_rate"] == want
    if seed0["misses"]:
        assert seed0["miss_closest_median"] > policy.env.config.goal_tolerance


def test_a_cached_comparison_needs_every_mode_and_deployed_mode(tmp_path, monkeypatch):
    """make reproduce reuses a comparison only with all of them; one that lacks a
    deployed mode is made again (by evaluation: its runs are current)."""
    import json

    from experiments import common

    monkeypatch.setattr(common, "RESULTS", tmp_path)
    path = tmp_path / "dubins1" / "comparison.json"
    path.parent.mkdir()
    full = {"config": compare.same_form(configs.get("dubins1")), "seeds": common.SEEDS,
            "modes": {m: {} for m in common.every_mode()}}
    path.write_text(json.dumps(full))
    assert common.cached_comparison("dubins1") == full
    del full["modes"]["dsrl+robust"]
    path.write_text(json.dumps(full))
    assert common.cached_comparison("dubins1") is None
