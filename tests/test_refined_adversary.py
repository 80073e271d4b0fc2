"""The refined adversary of ``evaluate`` (worst of 64 directions, then
projected gradient descent of the soft-min barrier through the rollout)
against a drift whose worst direction is known in closed form."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, evaluate
from dsrl_jax.policy import LoadedPolicy, init_actor_params


def test_soft_min_is_a_smooth_lower_bound_within_t_log_n():
    h = jnp.array([[0.3, -0.2], [1.0, 0.05], [2.0, -0.1]])
    t = evaluate.SOFTMIN_TEMPERATURE
    value = float(evaluate.soft_min(h))
    assert float(h.min()) - t * np.log(h.size) <= value <= float(h.min())


@pytest.fixture(scope="module")
def drifting_car():
    """dubins1 without a shield and with a zero actor (the box is symmetric, so
    u = 0): the car only drifts, x_k = x0 + k dt s under the shift s, from a
    fixed start (no spread, no prior noise). The sample at step k lies k dt
    |s| from x0 whatever the direction, so it is closest to the obstacle's
    centre c exactly when s points from x0 to c: that direction minimises
    min_k h = min_k |x_k - c|^2 - r^2, and the soft-min's by symmetry."""
    cfg = configs.get("dubins1").override(
        shield="none", **{"env.start_spread": (0.0, 0.0, 0.0),
                          "env.disturbance_std": (0.0, 0.0, 0.0),
                          # at 36.6 deg from the start, midway between two of
                          # the ring's points (5.625 deg apart)
                          "env.obstacles": ((1.6, 1.19, 0.5),)})
    params = init_actor_params(cfg, jax.random.PRNGKey(0))
    zero = jax.tree.map(lambda leaf: jnp.zeros_like(leaf)[None], params)
    policy = LoadedPolicy(cfg, zero, jnp.zeros((1, 3)))
    env = policy.env
    cx, cy, _ = env.config.obstacles[0]
    start = np.asarray(env.config.start[:2])
    toward = np.array([cx, cy]) - start
    assert env.horizon * env.config.dt * env.config.shift_size >= np.linalg.norm(toward), \
        "the drift must reach the obstacle within the horizon"
    return policy, toward / np.linalg.norm(toward)


def test_the_refined_shift_points_at_the_obstacle_within_two_steps(drifting_car):
    """The descent's last steps are REFINE_STEP * REFINE_DECAY^k rad of the
    unit sphere (0.77 deg for the last); it must end within two of them of the
    closed-form direction, closer than the 64-point ring can (up to 2.8 deg),
    and with the shift's size and support kept."""
    policy, want = drifting_car
    res = evaluate.evaluate(policy, "refined", episodes=2)
    entry = res["per_seed"][0]
    got = np.asarray(entry["direction"])
    assert got[2] == 0.0 and np.linalg.norm(got) == pytest.approx(1.0, abs=1e-5)
    angle = evaluate.direction_angle(got[:2], want)
    last = evaluate.REFINE_STEP * evaluate.REFINE_DECAY ** (evaluate.REFINE_STEPS - 1)
    assert angle <= 2 * np.degrees(last)
    assert evaluate.direction_angle(entry["grid_direction"][:2], want) > 2 * np.degrees(last)
    assert entry["min_h"] <= entry["grid"]["min_h"]
    assert res["size"] == policy.env.config.shift_size


def test_the_refined_adversary_is_never_weaker_than_its_grid(drifting_car):
    policy, _ = drifting_car
    res = evaluate.evaluate(policy, "refined", episodes=2)
    for entry in res["per_seed"]:
        assert (entry["violation_rate"], -entry["min_h"]) >= (
            entry["grid"]["violation_rate"], -entry["grid"]["min_h"])
