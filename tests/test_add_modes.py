"""experiments.add_modes refuses what it cannot merge: one line, exit 2, nothing trained."""

import json

from dsrl_jax import configs
from dsrl_jax.experiment import compare
from experiments import add_modes


def test_unknown_mode_is_one_line_and_exit_2(capsys):
    assert add_modes.main(["--env", "quad", "--modes", "dsrl-nonsense"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown mode(s) dsrl-nonsense" in err[0]


def test_a_comparison_of_another_config_is_refused(tmp_path, monkeypatch, capsys):
    """Merging runs of today's default into a comparison made with another
    config would put incomparable rows side by side."""
    other = compare.same_form(configs.get("quad").override(episodes=7))
    (tmp_path / "quad.json").write_text(json.dumps({"config": other, "seeds": 5,
                                                    "modes": {}}))
    monkeypatch.setattr(add_modes, "COMMITTED", tmp_path)
    monkeypatch.setattr(add_modes, "RESULTS", tmp_path / "results")
    assert add_modes.main(["--env", "quad", "--modes", "dsrl-margin"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another config or seed count" in err[0]
    assert not (tmp_path / "results").exists()  # nothing trained
