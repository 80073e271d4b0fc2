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
    deployed = compare.deployed_modes()
    assert deployed == {f"{m}+robust": m for m in compare.MODES if m not in ("none", "robust")}
    assert compare.deployed_modes(("none", "robust")) == {}


def test_a_deployed_mode_is_its_trained_policy_evaluated_behind_robust(tmp_path, monkeypatch):
    """The comparison's deployed row is what evaluating the trained actors behind
    the robust shield gives, it reuses the trained mode's training summary, and
    the runs table counts that training once."""
    import json

    from dsrl_jax import evaluate
    from dsrl_jax.policy import load_policy
    from experiments import make_table

    monkeypatch.setattr(evaluate, "SHIFTS", ("nominal",))
    cfg = cli.build_config("probe", "nominal", None,
                           ["episodes=2", "chunk_episodes=2", "warmup_steps=30",
                            "buffer_capacity=500", "env.horizon=20", "ddpg.batch_size=16",
                            "ddpg.actor_hidden=(16,)", "ddpg.critic_hidden=(16,)"])
    res = compare.compare(cfg, tmp_path, seeds=1, modes=("nominal",), episodes_eval=2,
                          progress=False, log=lambda _: None)
    assert set(res["modes"]) == {"nominal", "nominal+robust"}
    entry = res["modes"]["nominal+robust"]
    assert compare.is_deployed(entry) and not compare.is_deployed(res["modes"]["nominal"])
    assert entry["deployed"] == {"trained_as": "nominal", "shield": "robust"}
    assert entry["train"] == res["modes"]["nominal"]["train"]
    behind = evaluate.evaluate(load_policy(tmp_path / "nominal").with_shield("robust"),
                               "nominal", 2)
    assert entry["eval"]["nominal"]["per_seed"] == behind["per_seed"]
    assert entry["eval"]["nominal"]["shield"] == "robust"
    assert (tmp_path / "nominal" / "eval-nominal-robust-shield.json").exists()
    # The goal-miss diagnosis replays the evaluation's own unshifted episodes.
    from experiments import diagnose_goal_miss

    seed0 = diagnose_goal_miss.seed_misses(load_policy(tmp_path / "nominal").with_shield(
        "robust"), 0, 2)
    assert seed0["success_rate"] == behind["per_seed"][0]["success_rate"]
    assert seed0["misses"] == round(2 * (1 - seed0["success_rate"]))
    stored = json.loads((tmp_path / "comparison.json").read_text())
    assert stored["modes"].keys() == res["modes"].keys()
    for mode in stored["modes"].values():  # ten minutes of training, read from both rows
        mode["train"]["train_seconds"] = 600.0
    runs_row = next(line for line in make_table.full([stored]).splitlines()
                    if line.startswith("| probe | 1 |"))
    assert runs_row.endswith("| 10 |")
