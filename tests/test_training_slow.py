"""Slow checks on the tuned defaults, trained as users train them
(``runner.run``, 2 seeds, the nominal shield).

What is specified here follows from the rows, not from a training outcome:
dubins2's and quad2's sampled-data rows and quad's margin make a satisfied row
imply ``h(x+) >= (1 - k1 dt) h(x)`` on the sampled plant whenever the rows'
disturbance is the true one. With the prior's spread set to 0 (the episode
disturbance is the rows' one), a barrier can therefore be crossed only in a
step whose QP was infeasible: every episode that crosses h = 0 by more than
float32 rounding must have an infeasible step. Whether a default *learns*
(success, return) varies with the machine's float rounding; it is reported in
each run's ``summary.json`` and measured by the comparisons (``make
reproduce``, docs/results.md), not asserted.
Run with ``pytest -m slow``; CI runs them.
"""

import pytest

from dsrl_jax import configs
from dsrl_jax.experiment import runner


def check_rows_hold(name, tmp_path):
    env_cfg = configs.get(name).env_config
    config = configs.get(name).override(
        **{"env.disturbance_std": (0.0,) * len(env_cfg.disturbance_std)})
    assert config.shield == "nominal"
    # The check is per episode: another seed adds samples of it, not a case.
    runner.run(config, tmp_path / name, seeds=2, progress=False)
    rows = runner.read_metrics(tmp_path / name)
    # A step that keeps the row keeps h(x+) >= (1 - k1 dt) h(x) up to float32
    # rounding of h itself: |h| stays below ~100 on these tasks (|r| < 10 m),
    # and 100 * 64 eps(float32) ~ 8e-4, so a crossing deeper than 1e-3 in an
    # episode whose every QP was feasible breaks the rows' guarantee.
    unexplained = [r for r in rows if r["infeasible"] == 0 and r["min_h"] < -1e-3]
    assert not unexplained, (f"{name}: {len(unexplained)} episodes crossed h = 0 with every "
                             f"QP feasible, e.g. {unexplained[0]}")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["quad2", "quad", "dubins2"])  # the longest first
def test_rows_hold_on_the_sampled_plant_when_they_know_the_disturbance(name, tmp_path):
    check_rows_hold(name, tmp_path)
