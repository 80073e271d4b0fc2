"""experiments/control_uncertainty.py: the shields it puts a policy behind, and
its exact count of actions that are not safe for the whole gain ball."""

import jax
import jax.numpy as jnp

from dsrl_jax import configs
from dsrl_jax.policy import LoadedPolicy, init_actor_params
from experiments import control_uncertainty as cu


def _diving_policy(mode="nominal", seeds=1):
    """Actors that fly outward at full lateral thrust and the least vertical
    thrust, straight at the cone's wall, so that every shield must act."""
    cfg = configs.get("quad_gain").override(shield=mode)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    params = jax.vmap(lambda k: init_actor_params(cfg, k))(keys)
    env = cfg.make_env()
    dive = jnp.array([env.config.action_high[0], 0.0, env.config.action_low[2]])
    return LoadedPolicy(cfg, params, jnp.zeros((seeds, 3)), actor_factory=lambda _: (
        lambda obs: dive))


def test_behind_builds_the_robust_shield_with_the_chosen_rows():
    for inner in ("cube", "linearised"):
        policy = cu.behind(_diving_policy(), inner)
        assert policy.shield == "robust"
        assert policy.config.env_config.robust_inner == inner
        assert float(jnp.max(jnp.abs(policy.omega))) == 0.0  # the prior's gains


def test_cube_rows_leave_no_action_unsafe_for_the_ball_and_the_others_do():
    """The cube rows are a proof for every gain in the ball: no executed action
    fails the exact worst case. The nominal rows (gain 1) hold the diving
    policy at the boundary that gain 1 allows, which lower gains cross; the
    linearised row is the cone's tangent at the proposal, which the shield
    moves, so it is not a proof either."""
    nominal = cu.exact_safety(_diving_policy(), episodes=2)
    cube = cu.exact_safety(cu.behind(_diving_policy(), "cube"), episodes=2)
    linearised = cu.exact_safety(cu.behind(_diving_policy(), "linearised"), episodes=2)
    assert nominal["unsafe_steps"] > 0
    assert linearised["unsafe_steps"] > 0
    assert cube["unsafe_steps"] == 0
    # Not vacuous: the cube rows hold the diving actor at their boundary. The
    # cube's extra caution rho (|g|_1 - |g|) vanishes where the cone's
    # gradient g lies along one axis, as at the steps where the corrected
    # action has u_x ~ 0, so the episode's least worst case is ~0.
    assert cube["min_worst_case_value"] < 1e-2
    assert cube["steps"] == 2 * configs.get("quad_gain").env_config.horizon
