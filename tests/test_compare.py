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
