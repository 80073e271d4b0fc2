"""experiments/diagnose_objective.py on the probe, whose slack maximiser is
c + rho (tests/test_probe.py), and the records table it feeds."""

import json
import shutil

import pytest

from dsrl_jax import configs
from dsrl_jax.experiment import runner
from experiments import diagnose_objective, objective_records


@pytest.fixture(scope="module")
def slack_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("probe") / "dsrl-slack"
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="slack")
    runner.run(cfg, run_dir, seeds=2, progress=False, log=lambda *_: None)
    return run_dir


def test_the_learned_omega_meets_its_first_order_condition_on_the_probe(slack_run):
    """On the probe omega ends at c + rho with a positive slack gradient (a
    binding wall row, dS/dw = 2 lam > 0): gradient and omega - c point the
    same way, 0 degrees, and the multipliers' envelope direction is the
    gradient's (the same states)."""
    assert diagnose_objective.main(["--run", str(slack_run), "--states", "256"]) == 0
    result = json.loads((slack_run / "diagnose_objective.json").read_text())
    assert result["objective"] == "slack" and len(result["seeds"]) == 2
    for row in result["seeds"]:
        assert row["omega_dist"] == pytest.approx(row["rho"], abs=1e-6)
        assert row["gradient"][0] > 0
        assert row["foc_angle_deg"] == 0.0 and row["envelope_vs_gradient_deg"] == 0.0


def test_a_run_that_is_not_dsrl_is_refused_in_one_line(slack_run, tmp_path, capsys):
    # The dsrl run's files under a config of the nominal shield: a nominal run.
    run_dir = tmp_path / "nominal"
    shutil.copytree(slack_run, run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps({**config, "shield": "nominal"}))
    assert diagnose_objective.main(["--run", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "needs dsrl" in err


def test_the_committed_records_table_is_current():
    assert objective_records.main(["--check"]) == 0
