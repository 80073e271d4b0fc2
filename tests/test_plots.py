"""Figures drawn from a run folder's metrics.csv (synthetic records, no training)."""

import matplotlib.image
import numpy as np
import pytest

from dsrl_jax.experiment import plots, records


def _write_run(run_dir, omega_dist: float, seeds=2, episodes=5):
    metrics = {c: np.zeros((seeds, episodes)) for c in records.METRIC_COLUMNS}
    metrics["violations"] = np.arange(seeds * episodes, dtype=float).reshape(seeds, episodes)
    metrics["omega_dist"] = np.full((seeds, episodes), omega_dist)
    metrics["omega"] = np.zeros((seeds, episodes, 3))
    run_dir.mkdir()
    records.append_metrics(run_dir, records.metric_rows(metrics, 0, 1.0))
    return run_dir


@pytest.mark.parametrize("omega_dist, panels", [(0.2, 3), (0.0, 2)])
def test_the_learning_curve_shows_training_safety_and_omega_where_it_is_learned(
        tmp_path, omega_dist, panels):
    """Return and violating training steps always; |omega - c| only where omega
    moved off the prior mean. The figure is 2.2 + 1.8 panels inches tall at
    120 dpi, so its pixel height says how many panels it drew."""
    out = plots.learning_curve(_write_run(tmp_path / "run", omega_dist))
    height = matplotlib.image.imread(out).shape[0]
    assert height == round(120 * (2.2 + 1.8 * panels))
