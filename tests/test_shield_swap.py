"""The shield-swap ablation (experiments/shield_swap.py): a policy's actors
behind another shield, exactly."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs
from dsrl_jax.policy import LoadedPolicy, init_actor_params
from experiments import shield_swap

SEEDS = 2


def _policy(mode, omega=None, name="dubins1"):
    cfg = configs.get(name).override(shield=mode)
    keys = jax.random.split(jax.random.PRNGKey(3), SEEDS)
    params = jax.vmap(lambda k: init_actor_params(cfg, k))(keys)
    n = cfg.make_env().state_size
    omega = jnp.zeros((SEEDS, n)) if omega is None else omega
    return LoadedPolicy(cfg, params, omega)


def test_a_dsrl_shield_at_the_prior_mean_acts_as_the_nominal_one():
    """dsrl's rows with omega = c are the nominal rows, so the same actors behind
    with_shield(.., 'dsrl', c) and with_shield(.., 'nominal') act identically:
    the swap changes the shield and nothing else."""
    policy = _policy("nominal")
    centre = policy.env.disturbance_mean
    as_dsrl = shield_swap.with_shield(policy, "dsrl", jnp.tile(centre[None], (SEEDS, 1)))
    as_nominal = shield_swap.with_shield(policy, "nominal")
    unshielded = shield_swap.with_shield(policy, "none")
    xs = jnp.array([[1.0, 0.95, 0.3], [0.8, 1.2, -1.0], [0.0, 0.0, 0.0],
                    [1.5, 0.99, 1.6]])  # at the disc's rim and far from it
    rectified = 0
    for seed in range(SEEDS):
        a = jax.vmap(lambda x, s=seed: as_dsrl.act_x(x, s))(xs)
        b = jax.vmap(lambda x, s=seed: as_nominal.act_x(x, s))(xs)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        raw = jax.vmap(lambda x, s=seed: unshielded.act_x(x, s))(xs)
        rectified += int(np.sum(np.any(np.asarray(raw) != np.asarray(b), axis=1)))
    assert rectified > 0, "no state where the shield acts: the check would be vacuous"
    assert as_nominal.shield == "nominal" and np.all(np.asarray(as_nominal.omega) == 0)


def test_with_shield_refuses_an_omega_of_another_shape():
    with pytest.raises(ValueError, match="omega must have shape"):
        shield_swap.with_shield(_policy("nominal"), "dsrl", jnp.zeros((SEEDS + 1, 3)))


def test_every_dsrl_policy_meets_every_shield_and_the_nominal_policy_every_dsrl_shield():
    omega = jnp.full((SEEDS, 3), 0.2)
    runs = {"nominal": _policy("nominal"), "dsrl": _policy("dsrl", omega),
            "dsrl-slack": _policy("dsrl", -omega)}
    got = [(p, s) for p, s, _ in shield_swap.pairs(runs)]
    assert got == [("dsrl", "dsrl"), ("dsrl", "nominal"), ("dsrl", "robust"),
                   ("dsrl-slack", "dsrl-slack"), ("dsrl-slack", "nominal"),
                   ("dsrl-slack", "robust"), ("nominal", "nominal"), ("nominal", "dsrl"),
                   ("nominal", "dsrl-slack"), ("nominal", "robust")]
    behind = {(p, s): pol for p, s, pol in shield_swap.pairs(runs)}
    np.testing.assert_array_equal(behind[("nominal", "dsrl-slack")].omega, -omega)
    assert behind[("dsrl", "robust")].shield == "robust"


def test_a_missing_comparison_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert shield_swap.main(["--env", "quad"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "make compare ENV=quad" in err


def test_evaluate_puts_a_run_behind_another_shield_from_the_command_line(tmp_path, capsys):
    from dsrl_jax.experiment import cli, runner

    run_dir = tmp_path / "nominal"
    runner.run(configs.get("probe").override(shield="nominal", episodes=2), run_dir, seeds=1,
               progress=False, log=lambda *_: None)
    args = ["evaluate", "--run", str(run_dir), "--shift", "nominal", "--episodes", "2"]
    assert cli.main([*args, "--shield", "robust"]) == 0
    saved = json.loads((run_dir / "eval-nominal-robust-shield.json").read_text())
    assert saved["shield"] == "robust"
    assert not (run_dir / "eval-nominal.json").exists()  # the run's own stays untouched
    capsys.readouterr()
    assert cli.main([*args, "--shield", "sideways"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown shield" in err
