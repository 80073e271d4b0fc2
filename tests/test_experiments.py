"""The results generator (README table, docs/results.md) and its staleness check."""

import json
import re
from pathlib import Path

import pytest

from experiments import make_table

# Phrases that tell history instead of stating rules (history lives in CHANGELOG.md).
# Phrases that narrate history; spelled as character classes so that a search of
# the repository for the phrases themselves does not find this pattern.
HISTORY = re.compile(r"sessio[n] [0-9]|issu[e] [0-9]|earlie[r] host|thi[s] host|use[d] to|"
                     r"ol[d] default", re.IGNORECASE)


def _ev(viol, succ=0.9, seeds=(), direction=(1.0, 0.0, 0.0)):
    """One evaluation record; ``seeds`` gives per-seed (violation, success) pairs."""
    ev = {"across_seeds": {"violation_rate": {"mean": viol, "std": 0.1},
                           "success_rate": {"mean": succ, "std": 0.05},
                           "mean_return": {"mean": -250.0, "std": 12.0}},
          "pooled": {"min_h": -0.04}}
    if seeds:
        ev["per_seed"] = [{"seed": i, "direction": list(direction), "violation_rate": v,
                           "success_rate": s, "episodes": 32} for i, (v, s) in enumerate(seeds)]
    return ev


def _fake_comparison(root, env="dubins1", viol=0.25):
    res = {"env": env, "seeds": 5, "episodes": 150, "rho": 0.5,
           "modes": {"nominal": {"eval": {"adversarial": _ev(viol)}}}}
    path = root / "results" / env / "comparison.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(res))
    return path


def _full_comparison(env="dubins1", machine="A (AVX2)"):
    """Two seeds, three shielded modes, with the per-seed records a run writes."""
    modes = {}
    for mode, viol in (("nominal", 0.5), ("dsrl", 0.0625), ("robust", 0.0)):
        train = {"violation_rate": {"per_seed": [0.0, 0.0]},
                 "success_rate": {"per_seed": [1.0, 0.5]},
                 "whole_run": {"train_violating_episodes": [0, 3],
                               "eval_violating_episodes": [1, 0]},
                 "omega_final": [[0.3, 0.4, 0.0], [0.0, -0.5, 0.0]],
                 "train_seconds": 60.0, "machine": machine}
        modes[mode] = {"train": train, "eval": {
            "nominal": _ev(0.0, 1.0, [(0.0, 1.0), (0.0, 1.0)]),
            "adversarial": _ev(viol, 0.9, [(viol, 1.0), (viol, 0.8)])}}
    return {"env": env, "seeds": 2, "episodes": 150, "rho": 0.5, "machine": machine,
            "config": {"env_config": {"ambiguity_dims": None}}, "modes": modes}


def _paths(monkeypatch, tmp_path):
    monkeypatch.setattr(make_table, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(make_table, "env_dir", lambda e: tmp_path / "results" / e)
    monkeypatch.setattr(make_table, "README", tmp_path / "README.md")
    monkeypatch.setattr(make_table, "RESULTS_DOC", tmp_path / "docs" / "results.md")
    monkeypatch.setattr(make_table, "COMMITTED", tmp_path / "committed")


def test_table_is_generated_and_stale_check_fails(tmp_path, monkeypatch, capsys):
    _paths(monkeypatch, tmp_path)
    (tmp_path / "README.md").write_text(f"intro\n{make_table.START}\nold\n{make_table.END}\nend\n")
    path = _fake_comparison(tmp_path)
    assert make_table.main(["--check"]) == 1  # "old" is stale
    assert make_table.main([]) == 0
    text = (tmp_path / "README.md").read_text()
    assert "| dubins1 | nominal | 0.25 ± 0.10 | 0.90 ± 0.05 |" in text  # the headline
    assert "| dubins1 | nominal | adversarial |" not in text
    assert text.startswith("intro\n") and text.endswith("end\n")
    doc = (tmp_path / "docs" / "results.md").read_text()  # created with its blocks
    assert "| dubins1 | nominal | adversarial | 0.25 ± 0.10 | -0.040 | 0.90 ± 0.05 |" in doc
    assert make_table.main(["--check"]) == 0
    # A new result makes both documents stale again.
    data = json.loads(path.read_text())
    data["modes"]["nominal"]["eval"]["adversarial"]["across_seeds"]["violation_rate"]["mean"] = 0.5
    path.write_text(json.dumps(data))
    assert make_table.main(["--check"]) == 1
    assert "README.md and" in capsys.readouterr().err


def test_hand_written_text_around_the_results_tables_is_kept(tmp_path, monkeypatch):
    _paths(monkeypatch, tmp_path)
    (tmp_path / "README.md").write_text(f"{make_table.START}\n{make_table.END}\n")
    _fake_comparison(tmp_path)
    doc = tmp_path / "docs" / "results.md"
    doc.parent.mkdir()
    doc.write_text(f"# Results\n\nprose\n\n{make_table.FULL_START}\nold\n{make_table.FULL_END}\n"
                   "\nmore prose\n")
    assert make_table.main(["--check"]) == 1
    assert make_table.main([]) == 0
    text = doc.read_text()
    assert text.startswith("# Results\n\nprose\n\n") and text.endswith("\nmore prose\n")
    assert "old" not in text and make_table.main(["--check"]) == 0
    doc.write_text(text.replace("more prose", "other prose"))  # prose is not checked
    assert make_table.main(["--check"]) == 0


def test_table_check_on_a_fresh_clone_reads_the_committed_comparisons(tmp_path, monkeypatch):
    """Without results/ (a fresh clone), --check compares with docs/results/."""
    _paths(monkeypatch, tmp_path)
    path = _fake_comparison(tmp_path)
    (tmp_path / "committed").mkdir()
    path.rename(tmp_path / "committed" / "dubins1.json")
    body = make_table.table(root=tmp_path / "committed")
    (tmp_path / "README.md").write_text(f"{make_table.START}\n{body}{make_table.END}\n")
    results = make_table.comparisons(root=tmp_path / "committed")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "results.md").write_text(
        make_table.fill_doc("", make_table.doc_blocks(results)))
    assert make_table.main(["--check"]) == 0
    (tmp_path / "README.md").write_text(f"{make_table.START}\nold\n{make_table.END}\n")
    assert make_table.main(["--check"]) == 1


def test_table_claims_line_reads_the_targets_from_the_numbers():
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


def test_runs_table_names_the_machine_each_comparison_was_trained_on():
    def res(*machines, evaluated=None):
        modes = {f"m{i}": {"train": {} if m is None else {"machine": m}}
                 for i, m in enumerate(machines)}
        return {"env": "quad", "modes": modes,
                **({} if evaluated is None else {"machine": evaluated})}

    assert make_table.hosts(res("A (AVX2)", "A (AVX2)")) == ("A (AVX2)", "not recorded")
    assert make_table.hosts(res("A (AVX2)", "B (AVX-512)", evaluated="C")) == \
        ("A (AVX2); B (AVX-512)", "C")
    assert make_table.hosts(res("A (AVX2)", None, evaluated="C (AVX2)")) == \
        ("not recorded", "C (AVX2)")
    row = make_table.full([_full_comparison(machine="D (AVX2)")]).split("\n")
    assert "| dubins1 | 2 | 150 | 0.5 | 32 | D (AVX2) | D (AVX2) | 3 |" in row


def test_per_seed_tables_show_the_diagnoses_made_from_the_same_runs(tmp_path, monkeypatch):
    _paths(monkeypatch, tmp_path)
    res = _full_comparison()
    block = make_table.per_seed(res)
    # seed 1: final window 0% / 50%, worst shift nominal 50% / 80%, dsrl 6% / 80%
    assert "| 1 | 0% / 100% | 0% / 100% | 0% / 100% |" not in block
    assert "| 1 | 0% / 50% | 0% / 50% | 0% / 50% | 50% / 80% | 6% / 80% | 0% / 80% |" in block
    assert "(0.00, -0.50, 0.00) | 3 / 0 of 150 |" in block
    assert "true shifted mean" not in block  # no diagnosis committed
    (tmp_path / "committed").mkdir()
    seeds = [{"seed": i, "learned_omega": w, "learned": {"violation_rate": 0.0625,
                                                         "success_rate": 1.0},
              "true_mean": {"violation_rate": 0.0, "success_rate": 1.0},
              "prior_mean": {"violation_rate": 1.0, "success_rate": 0.0}}
             for i, w in enumerate(res["modes"]["dsrl"]["train"]["omega_final"])]
    diag = tmp_path / "committed" / "diagnose_direction_dubins1.json"
    diag.write_text(json.dumps({"env": "dubins1", "seeds": seeds}))
    block = make_table.per_seed(res)
    assert "| 0 | 6% / 100% | 0% / 100% | 100% / 0% |" in block
    assert "diagnose_direction --env dubins1" in block
    # A diagnosis of other runs (another learned omega) is left out, and named.
    seeds[1]["learned_omega"] = [0.5, 0.0, 0.0]
    diag.write_text(json.dumps({"env": "dubins1", "seeds": seeds}))
    block = make_table.per_seed(res)
    assert "true shifted mean" not in block and "diagnose_direction_dubins1.json" in block
    assert make_table.doc_blocks([res]).keys() == {
        (make_table.FULL_START, make_table.FULL_END), make_table.seeds_markers("dubins1")}


def test_generated_table_text_states_rules_not_history():
    """What the generator writes speaks of data, never of work periods or hosts
    by their history (provenance is a column of the runs table)."""
    root = Path(__file__).resolve().parents[1]
    results = make_table.comparisons(root=root / "docs" / "results") or [_full_comparison()]
    text = make_table.headline(results) + "".join(make_table.doc_blocks(results).values())
    assert not HISTORY.search(text), HISTORY.search(text)
    assert not HISTORY.search(Path(make_table.__file__).read_text())


def test_readme_table_and_results_page_match_the_committed_comparisons():
    """CI's staleness check: the generated blocks are what docs/results/*.json give."""
    root = Path(__file__).resolve().parents[1]
    committed = root / "docs" / "results"
    if not any(committed.glob("*.json")):
        pytest.skip("no committed comparisons yet (make reproduce writes docs/results/)")
    readme = (root / "README.md").read_text()
    assert make_table.readme_block(readme) == make_table.table(root=committed), (
        "README results table is stale: run `python -m experiments.make_table`")
    doc = (root / "docs" / "results.md").read_text()
    results = make_table.comparisons(root=committed)
    for (start, end), body in make_table.doc_blocks(results).items():
        assert start in doc and make_table.readme_block(doc, start, end) == body, (
            f"docs/results.md {start} is stale: run `python -m experiments.make_table`")


def test_quad2_lookahead_removes_the_input_limit_infeasibility():
    """The claim behind quad2's default: aggressive controllers drive the plain
    sampled-data row infeasible (and then across h = 0: an infeasible row is
    the only way through a satisfied HOCBF); with the 0.5 s lateral lookahead
    no QP is infeasible and nothing crosses."""
    from experiments.quad2_feasibility import stress

    plain = stress((1.0, 1.0), episodes=64, apex_depth=0.5, lookahead=0.0)
    ahead = stress((1.0, 1.0), episodes=64, apex_depth=0.5, lookahead=0.5)
    assert plain["infeasible_episodes"] > 0 and plain["violating_episodes"] > 0
    assert plain["violating_episodes"] <= plain["infeasible_episodes"]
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


def test_robust_variants_table_reads_each_record_beside_the_comparison(tmp_path, monkeypatch):
    _paths(monkeypatch, tmp_path)
    res = _full_comparison(env="dubins2")
    res["config"] = {"episodes": 300, "env_config": {"kappa": [1.0, 1.0]}}
    assert make_table.robust_variants("dubins2", res) is None  # no record committed
    folder = tmp_path / "committed" / "robust-train-shift" / "dubins2"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(
        {"episodes": 900, "train_shift": 1.0, "env_config": {"kappa": [2.0, 2.0]}}))
    (folder / "summary.json").write_text(json.dumps({"success_rate": {"mean": 0.75}}))
    for key, (viol, succ) in {"nominal": (0.0, 0.5), "adversarial": (0.0, 0.25)}.items():
        ev = {"pooled": {"violation_rate": viol, "success_rate": succ},
              "per_seed": [{"success_rate": succ + d} for d in (-0.25, 0.25)]}
        (folder / f"eval-{key}.json").write_text(json.dumps(ev))
    def ev(succ):
        return {"pooled": {"violation_rate": 0.0, "success_rate": succ},
                "per_seed": [{"seed": i, "direction": [1.0, 0.0, 0.0], "violation_rate": 0.0,
                              "success_rate": succ + d, "episodes": 32}
                             for i, d in enumerate((-0.25, 0.25))]}

    robust = res["modes"]["robust"]
    robust["train"]["success_rate"]["mean"] = 0.1
    for key, succ in (("nominal", 0.25), ("adversarial", 0.5)):
        robust["eval"][key]["pooled"] |= ev(succ)["pooled"]
        robust["eval"][key]["per_seed"] = ev(succ)["per_seed"]
    block = make_table.robust_variants("dubins2", res)
    rows = [line for line in block.splitlines() if line.startswith("| κ")]
    assert rows == ["| κ = (1, 1), 300 episodes (the comparison) | 10% | 0% / 25% | 0% / 50% "
                    "| — | 0%, 50% | 25%, 75% |",
                    "| κ = (2, 2), 900 episodes, train_shift 1 | 75% | 0% / 50% | 0% / 25% "
                    "| — | 25%, 75% | 0%, 50% |"]
    assert make_table.robust_variants_markers("dubins2") in make_table.doc_blocks([res])


def test_robust_variants_name_the_double_cone_of_a_quadcopter_record():
    base = {"episodes": 600, "env": "quad2", "env_config": {"kappa": [2.0, 2.0]}}
    closed = {**base, "env_config": {"kappa": [2.0, 2.0], "cone_nappes": 1}}
    double = {**base, "env_config": {"kappa": [2.0, 2.0], "cone_nappes": 2}}
    assert make_table._setting(closed) == "κ = (2, 2), 600 episodes"
    assert make_table._setting(double) == "κ = (2, 2), 600 episodes, the paper's double cone"
    # Schema 2 had no field: every quadcopter barrier was the double cone.
    assert make_table._setting({**base, "schema": 2}).endswith("the paper's double cone")
    assert make_table._setting({**base, "env": "dubins2", "schema": 2}) == \
        "κ = (2, 2), 600 episodes"


def _targets_comparison(env, modes):
    """``modes``: name -> (per-seed (violation, success) under the refined adversary,
    (violation, success) without a shift, for every seed)."""
    out = {}
    for mode, (shifted, (v0, s0)) in modes.items():
        n = len(shifted)
        out[mode] = {"eval": {
            "refined": _ev(sum(v for v, _ in shifted) / n, sum(s for _, s in shifted) / n,
                           shifted),
            "nominal": _ev(v0, s0, [(v0, s0)] * n)}}
    return {"env": env, "modes": out}


def test_targets_judge_pooled_and_per_seed_violations_and_success():
    res = _targets_comparison("dubins1", {
        "robust": ([(0.0, 1.0), (0.0, 0.9)], (0.0, 0.95)),
        # pooled 3.125% > 2% and one seed 6.25% > 5%; success without a shift 80% < 90%
        "dsrl": ([(0.0, 1.0), (0.0625, 1.0)], (0.0, 0.8)),
        # pooled 1.5625% <= 2% and no seed above 5%: met
        "dsrl-critic": ([(0.0, 0.95), (0.03125, 0.95)], (0.0, 0.9)),
        "nominal": ([(0.0, 1.0), (0.0, 1.0)], (0.03125, 1.0)),  # violates without a shift
    })
    assert make_table.target_misses(res, "robust") == []
    assert make_table.target_misses(res, "dsrl-critic") == []
    assert make_table.target_misses(res, "dsrl") == [
        "violations 3.1% > 2%", "a seed at 6.2% > 5%", "success without 80% < 90%"]
    assert make_table.target_misses(res, "nominal") == ["violations without a shift 3.1%"]
    block = make_table.targets([res])
    assert "- `dubins1`: `robust`, `dsrl-critic` meet every target." in block


def test_targets_judge_success_against_robust_where_the_force_is_near_the_authority():
    res = _targets_comparison("dubins2", {
        "robust": ([(0.0, 0.2), (0.0, 0.2)], (0.0, 0.1)),
        "dsrl": ([(0.0, 0.5), (0.0, 0.5)], (0.0, 0.4)),  # exactly robust's + 30: met
        "dsrl-slack": ([(0.0, 0.45), (0.0, 0.45)], (0.0, 0.9)),
    })
    assert make_table.target_misses(res, "dsrl") == []
    assert make_table.target_misses(res, "dsrl-slack") == [
        "success under the shift 45% < robust's + 30 = 50%"]
    block = make_table.targets([res])
    assert "| dubins2 | robust |" in block and "the success reference" in block
    assert "- `dubins2`: `dsrl` meets every target." in block
    # Without a refined or adversarial evaluation there is nothing to judge.
    assert make_table.target_misses({"env": "dubins1", "modes": {"dsrl": {"eval": {}}}},
                                    "dsrl") is None


def test_the_headline_shows_success_without_a_shift_and_each_modes_verdict():
    """robust: safe, 90% under the shift and 100% without: meets every target;
    dsrl: a seed at 6.25% > 5% misses them; none is not judged."""
    res = _full_comparison()
    res["modes"]["none"] = json.loads(json.dumps(res["modes"]["nominal"]))
    for mode in res["modes"].values():
        mode["train"].update(episodes=150, seeds=2)
    rows = {line.split(" | ")[1]: line for line in
            make_table.headline([res]).splitlines() if line.startswith("| dubins1 |")}
    assert rows["robust"] == ("| dubins1 | robust | 0.00 ± 0.10 | 0.90 ± 0.05 | 1.00 ± 0.05 | "
                              "1.0% | met |")
    assert rows["dsrl"].endswith("| 1.00 ± 0.05 | 1.0% | not met |")
    assert rows["none"].endswith("| – |")


def test_the_goal_miss_block_is_shown_only_for_the_runs_it_replayed():
    res = _full_comparison()
    seeds = [{"seed": 0, "success_rate": 1.0, "misses": 0},
             {"seed": 1, "success_rate": 1.0, "misses": 0}]
    diag = {"env": "dubins1", "modes": {"dsrl": seeds}, "markdown": "| the table |\n"}
    assert make_table.goal_miss(diag, res).startswith("| the table |")
    diag["modes"]["dsrl"][1] = {"seed": 1, "success_rate": 0.5, "misses": 16}
    assert "replayed other runs" in make_table.goal_miss(diag, res)


def test_the_targets_figure_plots_each_shielded_mode_against_its_envs_corner(tmp_path):
    from dsrl_jax.experiment.plots import targets_figure
    from experiments import fig_targets

    res = _full_comparison()
    res["modes"]["dsrl+robust"] = {**json.loads(json.dumps(res["modes"]["robust"])),
                                   "deployed": {"trained_as": "dsrl", "shield": "robust"}}
    panel = fig_targets.panel(res)
    assert panel["success_floor"] == make_table.MIN_SUCCESS  # dubins1: the absolute floor
    got = {p["mode"]: (p["success"], p["violation"], p["deployed"]) for p in panel["points"]}
    assert got == {"nominal": (0.9, 0.5, False), "dsrl": (0.9, 0.0625, False),
                   "robust": (0.9, 0.0, False), "dsrl+robust": (0.9, 0.0, True)}
    relative = fig_targets.panel({**res, "env": "dubins2"})
    assert relative["success_floor"] == 1.0  # robust's 0.9 + 0.3, capped at 1
    out = targets_figure([panel, relative], tmp_path / "t.png")
    assert out.stat().st_size > 0
