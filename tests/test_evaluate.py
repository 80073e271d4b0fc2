"""Evaluation under shift, load_policy, the evaluate/compare CLI's bad input."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, evaluate, load_policy
from dsrl_jax.experiment import cli, runner


@pytest.mark.parametrize("dims, count", [((0, 1), 16), ((3, 4, 5), 32), ((0, 1, 2, 3), 20)])
def test_shift_directions_are_unit_and_span_the_dims(dims, count):
    d = np.asarray(evaluate.shift_directions(6, dims, count))
    assert d.shape == (count, 6)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-6)
    other = [i for i in range(6) if i not in dims]
    np.testing.assert_array_equal(d[:, other], 0.0)
    assert np.linalg.matrix_rank(d) == len(dims)
    # Spread out: no half-space of the sub-space is empty of directions.
    assert np.abs(d.mean(axis=0)).max() < 0.2


@pytest.fixture(scope="module")
def trained_run(tiny, tmp_path_factory):
    """A dsrl run. What is tested here reads its files, whichever objective
    learned its omega: ``slack``, the cheaper one to compile."""
    run_dir = tmp_path_factory.mktemp("runs") / "dsrl"
    runner.run(tiny(shield="dsrl", episodes=4, omega_objective="slack"), run_dir, seeds=2,
               progress=False)
    return run_dir


def test_load_policy_acts_like_the_trained_learner(trained_run):
    pol = load_policy(trained_run)
    assert pol.shield == "dsrl" and pol.omega.shape == (2, 3) and pol.num_seeds == 2
    assert float(jnp.linalg.norm(pol.omega[0])) <= pol.config.rho + 1e-5
    state = pol.env.reset(jnp.array([0, 7], dtype=jnp.uint32))
    u = pol.act(state, seed=1)
    assert u.shape == (3,)
    assert np.all(u >= pol.env.action_low - 1e-6) and np.all(u <= pol.env.action_high + 1e-6)


def test_evaluate_writes_json_for_every_shift(trained_run):
    for shift in evaluate.SHIFTS:
        res = evaluate.evaluate_run(trained_run, shift, episodes=4)
        saved = json.loads((trained_run / f"eval-{shift}.json").read_text())
        assert saved["shift"] == shift and len(saved["per_seed"]) == 2
        rho = saved["rho"]
        assert saved["size"] == {"nominal": 0.0, "adversarial": rho, "random": rho,
                                 "beyond": 2 * rho, "refined": rho}[shift]
        for key in ("violation_rate", "min_h", "success_rate", "mean_return"):
            assert key in res["pooled"] and key in res["across_seeds"]
        if shift in ("adversarial", "beyond", "refined"):
            d = np.asarray(res["per_seed"][0]["direction"])
            np.testing.assert_allclose(np.linalg.norm(d), 1.0, rtol=1e-5)


def test_adversarial_picks_the_worst_direction(trained_run):
    pol = load_policy(trained_run)
    res = evaluate.evaluate(pol, "adversarial", episodes=3)
    key = jax.random.PRNGKey(1234)
    dirs = evaluate.shift_directions(3, pol.env.config.shift_dims, 16)
    keys = jax.random.split(key, 3)
    scores = []
    for d in dirs:
        m = evaluate._rollouts(pol, 0, jnp.tile(res["rho"] * d, (3, 1)), keys)
        scores.append((float(np.mean(m["violation"])), -float(np.min(m["min_h"]))))
    worst = max(range(16), key=lambda i: scores[i])
    np.testing.assert_allclose(res["per_seed"][0]["direction"], np.asarray(dirs[worst]),
                               atol=1e-6)
    assert res["per_seed"][0]["min_h"] == pytest.approx(-scores[worst][1], rel=1e-5)


def test_episode_fn_replays_the_evaluation_episodes_with_other_metrics(trained_run):
    """A diagnosis (here diagnose_settling's `settle`) measures the evaluation's
    own episodes: over one horizon its success and violation equal evaluate's."""
    from experiments.diagnose_settling import settle

    pol = load_policy(trained_run)
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    shifts = jnp.tile(0.2 * pol.env.config.shift_size * jnp.ones(3), (5, 1))

    def one_horizon(env, policy_fn, omega_hat, params, x0, w):
        return settle(env, policy_fn, omega_hat, params, x0, w, env.horizon)

    default = evaluate._episode_fn(pol)
    assert evaluate._episode_fn(pol) is default  # cached per metrics function
    fn = evaluate._episode_fn(pol, one_horizon)
    assert fn is not default and evaluate._episode_fn(pol, one_horizon) is fn
    ours = jax.device_get(fn(pol.seed_params(1), pol.omega[1], shifts, keys))
    theirs = jax.device_get(evaluate._rollouts(pol, 1, shifts, keys))
    np.testing.assert_array_equal(ours["success"], theirs["success"])
    np.testing.assert_array_equal(ours["violation"], theirs["violation"])
    assert set(ours) == {"success", "violation", "tail_distance", "tail_speed"}


def test_evaluate_bad_input(trained_run, tmp_path, capsys):
    with pytest.raises(ValueError, match="valid: nominal, adversarial, random, beyond, refined"):
        evaluate.evaluate(load_policy(trained_run), "sideways")
    assert cli.main(["evaluate", "--run", str(trained_run), "--shift", "sideways"]) == 2
    assert "valid: nominal, adversarial, random, beyond, refined" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["evaluate", "--run", str(empty), "--shift", "nominal"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    (empty / "config.json").write_text((trained_run / "config.json").read_text())
    (empty / "run.json").write_text((trained_run / "run.json").read_text())
    assert cli.main(["evaluate", "--run", str(empty), "--shift", "nominal"]) == 2
    assert "no saved policy" in capsys.readouterr().err


@pytest.mark.parametrize("override, match", [("env.rho=-1", "rho"),
                                             ("omega_lr=-0.05", "ascent")])
def test_dro_bad_config_exits_2(override, match, capsys):
    assert cli.main(["train", "--shield", "dsrl", "--set", override]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


@pytest.mark.slow  # a process pool: two fresh interpreters, each compiling
def test_compare_in_two_processes_gives_the_numbers_of_one(tiny, tmp_path):
    """jobs=2 trains modes in spawned processes: same numbers as in-process; a
    folder trained with another config is retrained, an up-to-date one reused."""
    from dsrl_jax.experiment import compare

    cfg = tiny(episodes=2)
    kw = dict(seeds=1, modes=("none", "nominal"), episodes_eval=2, progress=False)
    one = compare.compare(cfg, tmp_path / "one", log=lambda _: None, **kw)
    two = compare.compare(cfg, tmp_path / "two", log=lambda _: None, jobs=2, **kw)
    for mode in ("none", "nominal"):
        assert one["modes"][mode]["eval"] == two["modes"][mode]["eval"]
        assert (one["modes"][mode]["train"]["return"]
                == two["modes"][mode]["train"]["return"])
    logs = []
    compare.compare(cfg, tmp_path / "one", log=logs.append, **kw)
    assert not any("training" in line for line in logs)  # reused
    logs.clear()
    compare.compare(cfg.override(episodes=4), tmp_path / "one", log=logs.append,
                    **{**kw, "modes": ("none",)})
    assert sum("retraining" in line for line in logs) == 1
    with pytest.raises(ValueError, match="jobs"):
        compare.compare(cfg, tmp_path / "three", jobs=0, **kw)


def test_a_stored_config_matches_only_its_own_schema_and_fields():
    """Staleness of stored run configs: the same config matches; another schema
    version, a missing or an unknown field does not load (None), so its run is
    retrained instead of being reinterpreted."""
    from dsrl_jax.experiment import compare

    d1 = compare.same_form(configs.get("dubins1"))
    assert compare.saved_form(d1) == d1
    assert compare.is_current(d1, configs.get("dubins1"))
    assert not compare.is_current(d1, configs.get("dubins1").override(episodes=7))
    oldest = min(configs.MIGRATIONS)  # no migration reaches it from the version before
    assert compare.saved_form({**d1, "schema": oldest - 1}) is None
    assert compare.saved_form({k: v for k, v in d1.items() if k != "schema"}) is None
    no_gamma = {**d1, "ddpg": {k: v for k, v in d1["ddpg"].items() if k != "gamma"}}
    assert compare.saved_form(no_gamma) is None
    assert compare.saved_form({**d1, "ddpg": {**d1["ddpg"], "extra": 1}}) is None
    assert compare.saved_form({k: v for k, v in d1.items() if k != "omega_lr"}) is None
    assert compare.saved_form({**d1, "env": "cartpole"}) is None


def test_older_schemas_migrate_to_what_their_fields_meant():
    """A schema-2 config (before cone_nappes, the omega objectives and CVaR)
    reads as the double cone, the return objective and the plain mean; a
    schema-3 one as the plain mean; a schema-4 one trained on the prior alone;
    a schema-5 one (before the margin objective) with the default shift count;
    a schema-6 one with the margin's soft-min over every rollout (share 0);
    a schema-7 one without a final refinement (0 steps)."""
    from dsrl_jax.experiment import compare

    now = compare.same_form(configs.get("quad").override(**{"env.cone_nappes": 2}))
    v7 = {k: v for k, v in now.items()
          if k not in ("omega_final_steps", "omega_final_scale")} | {"schema": 7}
    assert compare.saved_form(v7) == now
    assert configs.Config.from_dict(v7).omega_final_steps == 0
    v6 = {k: v for k, v in v7.items() if k != "omega_shift_share"} | {"schema": 6}
    assert compare.saved_form(v6) == now
    margin = {**v6, "omega_objective": "margin"}
    assert configs.Config.from_dict(margin).omega_shift_share == 0.0
    v5 = {k: v for k, v in v6.items() if k != "omega_shifts"} | {"schema": 5}
    assert compare.saved_form(v5) == now
    v4 = {k: v for k, v in v5.items() if k != "train_shift"} | {"schema": 4}
    assert compare.saved_form(v4) == now  # trained on the prior alone
    v3 = {k: v for k, v in v4.items() if k != "omega_cvar"} | {"schema": 3}
    assert compare.saved_form(v3) == now
    v2 = {k: v for k, v in v3.items() if k not in ("omega_objective", "omega_states")}
    v2 = v2 | {"schema": 2, "env_config": {k: v for k, v in now["env_config"].items()
                                           if k != "cone_nappes"}}
    migrated = configs.Config.from_dict(v2)
    assert migrated.omega_objective == "return" and migrated.omega_cvar == 1.0
    assert migrated.env_config.cone_nappes == 2


def test_machine_line_names_the_vector_extension():
    """Reports record the CPU's vector width: XLA's CPU rounding follows it."""
    from dsrl_jax.experiment import machine

    assert machine.vector_extension({"fpu", "avx", "avx2", "avx512f"}) == "AVX-512"
    assert machine.vector_extension({"avx", "avx2"}) == "AVX2"
    assert machine.vector_extension({"sse2"}) is None
    line = machine.describe()
    assert "cores, Python" in line and "jax" in line


def test_landscape_diagnosis_scans_the_loss_and_evaluates_both_omegas(trained_run, monkeypatch,
                                                                        tmp_path):
    """experiments.diagnose_landscape: its best candidate is the scan's maximum,
    and its evaluation with the learned omega is the protocol's own."""
    from experiments import diagnose_landscape as dl

    monkeypatch.setattr(dl, "env_dir", lambda env: trained_run.parent)
    monkeypatch.setattr(dl, "write_result", lambda name, data: tmp_path / name)
    res = dl.diagnose("dubins1")
    pol = load_policy(trained_run)
    own = evaluate.evaluate(pol, "adversarial", episodes=dl.EPISODES)
    for row, entry in zip(res["seeds"], own["per_seed"], strict=True):
        center = jnp.asarray(pol.env.disturbance_mean, jnp.float32)
        cands = center + pol.config.rho * evaluate.shift_directions(3, (0, 1, 2), 64)
        # The learned omega first, then the candidates, as diagnose scans them.
        learned, values = np.split(dl.loss_on_the_sphere(
            pol, row["seed"], jnp.concatenate([pol.omega[row["seed"]][None], cands])), [1])
        assert row["learned_loss"] == pytest.approx(float(learned[0]), rel=1e-6)
        assert row["best_loss"] == pytest.approx(float(values.max()), rel=1e-6)
        assert row["candidates_above_learned"] == int(np.sum(values > row["learned_loss"]))
        assert row["adversarial_with_learned"]["violation_rate"] == entry["violation_rate"]
        assert row["adversarial_with_learned"]["min_h"] == pytest.approx(entry["min_h"])
    # The substituted policy leaves the loaded one alone.
    other = dl.with_omega(pol, jnp.zeros_like(pol.omega))
    assert float(jnp.abs(pol.omega).sum()) > 0 and float(jnp.abs(other.omega).sum()) == 0
