"""The README table generator and its staleness check."""

import json
from pathlib import Path

import pytest

from experiments import make_table


def _fake_comparison(root, env="dubins1", viol=0.25):
    ev = {"across_seeds": {"violation_rate": {"mean": viol, "std": 0.1},
                           "success_rate": {"mean": 0.9, "std": 0.05},
                           "mean_return": {"mean": -250.0, "std": 12.0}},
          "pooled": {"min_h": -0.04}}
    res = {"env": env, "seeds": 5, "episodes": 150, "rho": 0.5,
           "modes": {"nominal": {"eval": {"adversarial": ev}}}}
    path = root / "results" / env / "comparison.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(res))
    return path


def test_table_is_generated_and_stale_check_fails(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(make_table, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(make_table, "env_dir", lambda e: tmp_path / "results" / e)
    monkeypatch.setattr(make_table, "README", tmp_path / "README.md")
    (tmp_path / "README.md").write_text(f"intro\n{make_table.START}\nold\n{make_table.END}\nend\n")
    path = _fake_comparison(tmp_path)
    assert make_table.main(["--check"]) == 1  # "old" is stale
    assert make_table.main([]) == 0
    text = (tmp_path / "README.md").read_text()
    assert "| dubins1 | nominal | adversarial | 0.25 ± 0.10 | -0.040 | 0.90 ± 0.05 |" in text
    assert text.startswith("intro\n") and text.endswith("end\n")
    assert make_table.main(["--check"]) == 0
    # A new result makes the README stale again.
    data = json.loads(path.read_text())
    data["modes"]["nominal"]["eval"]["adversarial"]["across_seeds"]["violation_rate"]["mean"] = 0.5
    path.write_text(json.dumps(data))
    assert make_table.main(["--check"]) == 1


def test_check_on_a_fresh_clone_reads_the_committed_comparisons(tmp_path, monkeypatch):
    """Without results/ (a fresh clone), --check compares with docs/results/."""
    monkeypatch.setattr(make_table, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(make_table, "env_dir", lambda e: tmp_path / "results" / e)
    monkeypatch.setattr(make_table, "README", tmp_path / "README.md")
    monkeypatch.setattr(make_table, "COMMITTED", tmp_path / "committed")
    path = _fake_comparison(tmp_path)
    (tmp_path / "committed").mkdir()
    path.rename(tmp_path / "committed" / "dubins1.json")
    body = make_table.table(root=tmp_path / "committed")
    (tmp_path / "README.md").write_text(f"{make_table.START}\n{body}{make_table.END}\n")
    assert make_table.main(["--check"]) == 0
    (tmp_path / "README.md").write_text(f"{make_table.START}\nold\n{make_table.END}\n")
    assert make_table.main(["--check"]) == 1


def test_claims_line_reads_the_targets_from_the_numbers():
    def ev(viol, succ):
        return {"across_seeds": {"violation_rate": {"mean": viol, "std": 0.0},
                                 "success_rate": {"mean": succ, "std": 0.0}}}

    def res(dsrl_viol):
        modes = {m: {"eval": {"adversarial": ev(va, 0.95), "nominal": ev(0.0, 1.0)}}
                 for m, va in (("nominal", 0.44), ("dsrl", dsrl_viol), ("robust", 0.0))}
        return {"env": "dubins1", "modes": modes}

    good = make_table.claims(res(0.0))
    assert "dsrl violates in 0% with 95% success" in good and "not met" not in good
    assert "44 points more" in good and "no shielded mode violates" in good
    bad = make_table.claims(res(0.2))
    assert bad.count("**not met**") == 2 and "24 points more" in bad  # robust is still met


def test_table_names_the_host_each_comparison_was_trained_on():
    def res(*machines):
        modes = {f"m{i}": {"train": {} if m is None else {"machine": m}}
                 for i, m in enumerate(machines)}
        return {"env": "quad", "modes": modes}

    assert make_table.hosts(res("A (AVX2)", "A (AVX2)")) == "`quad`: trained on A (AVX2)"
    assert make_table.hosts(res("A (AVX2)", "B (AVX-512)")) == \
        "`quad`: trained on A (AVX2); B (AVX-512)"
    assert "does not record" in make_table.hosts(res("A (AVX2)", None))
    evaluated = {**res("A (AVX2)", None), "machine": "C (AVX2)"}
    assert make_table.hosts(evaluated) == \
        "`quad`: evaluated on C (AVX2) (training host not recorded)"


def test_readme_table_matches_the_committed_comparisons():
    """CI's staleness check: the README block is what docs/results/*.json give."""
    root = Path(__file__).resolve().parents[1]
    committed = root / "docs" / "results"
    if not any(committed.glob("*.json")):
        pytest.skip("no committed comparisons yet (make reproduce writes docs/results/)")
    readme = (root / "README.md").read_text()
    assert make_table.readme_block(readme) == make_table.table(root=committed), (
        "README results table is stale: run `python -m experiments.make_table`")


def test_quad2_lookahead_removes_the_input_limit_infeasibility():
    """The claim behind quad2's default: aggressive controllers drive the plain
    sampled-data row infeasible (and across h = 0); with the 0.5 s lateral
    lookahead no QP is infeasible and nothing crosses."""
    from experiments.quad2_feasibility import stress

    plain = stress((1.0, 1.0), episodes=64, apex_depth=0.5, lookahead=0.0)
    ahead = stress((1.0, 1.0), episodes=64, apex_depth=0.5, lookahead=0.5)
    assert plain["infeasible_episodes"] > 0.2 and plain["violating_episodes"] > 0.1
    assert ahead["infeasible_episodes"] == 0.0 and ahead["violating_episodes"] == 0.0
    assert ahead["worst_h"] > 0


def test_nominal_stress_dubins2_sampled_rows_stop_the_crossings():
    """The claim behind dubins2's sampled-data rows: aggressive PD controllers
    cross h = 0 through the paper's continuous rows even when the rows'
    disturbance is the true one; through the sampled-data rows none does, with
    or without the prior's spread."""
    from experiments.nominal_stress import stress

    continuous = stress("dubins2", episodes=512, discrete_time_margin=False)
    sampled = stress("dubins2", episodes=512)
    assert continuous["no_mismatch"]["crossing_episodes"] > 0
    assert continuous["no_mismatch"]["infeasible_episodes"] == 0
    for case in ("no_mismatch", "prior_draws"):
        assert sampled[case]["crossing_episodes"] == 0 and sampled[case]["worst_h"] > 0


def test_settling_offset_of_a_memoryless_pd_controller_is_force_over_gain():
    """What diagnose_settling measures: a state-feedback policy with position
    gain K under a constant force f comes to rest |f| / K from the goal."""
    import jax.numpy as jnp

    from dsrl_jax import envs
    from dsrl_jax.shield import ShieldParams
    from experiments.diagnose_settling import settle

    env = envs.make("dubins2", start=(2.5, 2.5, 0.3, 0.0, 0.0, 0.0))
    gain, damping = 2.0, 2.5

    def pd(obs):  # obs: (p - goal, sin theta, cos theta, v, theta rate)
        s, c = obs[2], obs[3]
        world = -gain * obs[0:2] - damping * obs[4:6]
        body = jnp.array([c * world[0] + s * world[1], -s * world[0] + c * world[1]])
        return jnp.concatenate([body, jnp.array([-jnp.arctan2(s, c) - obs[6]])])

    x0 = jnp.asarray(env.config.start)
    force = jnp.zeros(6).at[3].set(0.4).at[4].set(-0.3)
    m = settle(env, pd, force, ShieldParams(mode="none", kappa=(1.0, 1.0)), x0, force, 400)
    assert float(m["tail_distance"]) == pytest.approx(0.5 / gain, abs=5e-3)
    assert float(m["tail_speed"]) < 1e-3
