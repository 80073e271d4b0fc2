"""Environments: the paper's equations, brax interop, differentiability, bad input."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from brax.envs.wrappers import training

from dsrl_jax import envs
from dsrl_jax.envs.dubins import rotation

NAMES = ("dubins1", "dubins2", "quad", "quad2")


def test_names_are_the_four_systems_their_variants_and_the_probe():
    assert envs.names() == (*NAMES, "dubins1_discs", "quad_gain", "probe")


def test_three_disc_field_is_dubins1_with_three_barriers():
    """dubins1_discs is dubins1's car among three discs: the same vector field,
    one relative-degree-1 barrier per disc, h_j = |p - c_j|^2 - r_j^2, so its
    shield is a three-row QP."""
    one, three = envs.make("dubins1"), envs.make("dubins1_discs")
    assert three.relative_degrees == (1, 1, 1)
    x = jnp.array([0.9, 1.8, 0.4])
    np.testing.assert_array_equal(np.asarray(one.dynamics(x)[1]), np.asarray(three.dynamics(x)[1]))
    expected = [(0.9 - cx) ** 2 + (1.8 - cy) ** 2 - r ** 2 for cx, cy, r in three.config.obstacles]
    np.testing.assert_allclose(np.asarray(three.barriers(x)), expected, rtol=1e-6)
    assert len(three.config.obstacles) == 3
    assert three.config.obstacles[0] == one.config.obstacles[0]


# ---------------------------------------------------------------- the equations
def _paper_vector_field(name, env, x, u):
    """The paper's right-hand sides, written out by hand (no env code)."""
    if name == "dubins1":  # eq. dubinskinematics
        th = x[2]
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        return R @ u
    if name == "dubins2":  # eq. 2dubinskinematics
        th = x[2]
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        return np.concatenate([x[3:6], R @ u])
    g = env.config.gravity
    if name == "quad":  # eq. Quadkinematics with v = T(sin th, cos th sin ph, cos th cos ph)
        return u - np.array([0, 0, g])
    return np.concatenate([x[3:6], u - np.array([0, 0, g])])


@pytest.mark.parametrize("name", NAMES)
def test_dynamics_match_paper(name):
    env = envs.make(name)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(5):
            x = rng.normal(size=env.state_size)
            u = rng.normal(size=env.action_size)
            got = np.asarray(env.vector_field(jnp.asarray(x), jnp.asarray(u)))
            np.testing.assert_allclose(got, _paper_vector_field(name, env, x, u), atol=1e-12)


def test_quad_attitude_mapping_roundtrip():
    theta, phi, thrust = 0.2, -0.3, 11.0
    v = envs.attitude_to_thrust(jnp.array(theta), jnp.array(phi), jnp.array(thrust))
    back = envs.thrust_to_attitude(v)
    np.testing.assert_allclose(np.array(back), [theta, phi, thrust], rtol=1e-5)
    # The thrust vector reproduces eq. Quadkinematics' velocity terms.
    expected = thrust * np.array(
        [np.sin(theta), np.cos(theta) * np.sin(phi), np.cos(theta) * np.cos(phi)]
    )
    np.testing.assert_allclose(np.array(v), expected, rtol=1e-6)


def test_quad_barrier_is_paper_cone():
    env = envs.make("quad", cone_half_angle=0.5, start=(1.0, 0.0, 6.0))
    x = jnp.array([1.0, -2.0, 4.0])
    cot2 = 1.0 / math.tan(0.5) ** 2
    expected = 16.0 - cot2 * (1.0 + 4.0)
    np.testing.assert_allclose(env.barriers(x), [expected], atol=1e-5)


def test_rk4_is_exact_for_constant_fields_and_fourth_order_for_rotation():
    quad = envs.make("quad")
    x, u, w = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, -0.5, 10.0]), jnp.array([0.1, 0, 0])
    expected = x + quad.dt * (u + w - jnp.array([0.0, 0.0, quad.config.gravity]))
    np.testing.assert_allclose(quad.transition(x, u, w), expected, rtol=1e-6)

    # dubins1 with a constant turn rate has a closed-form solution.
    with jax.enable_x64(True):
        ux, uy, c = 0.7, -0.2, 1.3
        for dt in (0.1, 0.05):
            env = envs.make("dubins1", dt=dt)
            x1 = env.transition(jnp.zeros(3), jnp.array([ux, uy, c]), jnp.zeros(3))
            # integral of R(c t) (ux, uy) over [0, dt]
            px = (ux * np.sin(c * dt) + uy * (np.cos(c * dt) - 1)) / c
            py = (ux * (1 - np.cos(c * dt)) + uy * np.sin(c * dt)) / c
            err = np.abs(np.asarray(x1) - [px, py, c * dt]).max()
            assert err < 1e-6 * (dt / 0.1) ** 5 * 10
            assert err > 0  # it is a real approximation, not the closed form


# ---------------------------------------------------------------- brax interop
@pytest.mark.parametrize("name", NAMES)
def test_reset_step_jit_vmap_1024_keys(name):
    env = envs.make(name)
    keys = jax.random.split(jax.random.PRNGKey(0), 1024)
    state = jax.jit(jax.vmap(env.reset))(keys)
    chex.assert_shape(state.pipeline_state, (1024, env.state_size))
    chex.assert_shape(state.obs, (1024, env.observation_size))
    actions = jnp.zeros((1024, env.action_size))
    nxt = jax.jit(jax.vmap(env.step))(state, actions)
    chex.assert_tree_all_finite(nxt.pipeline_state)
    chex.assert_shape(nxt.reward, (1024,))
    # Initial states and disturbances differ between keys.
    assert np.unique(np.asarray(state.pipeline_state[:, 0])).size > 1000
    assert np.unique(np.asarray(state.info["disturbance"])[:, env.config.shift_dims[0]]).size > 1000


@pytest.mark.parametrize("name", NAMES)
def test_brax_training_wrap_auto_resets(name):
    env = envs.make(name)
    wrapped = training.wrap(env, episode_length=5)
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    state = jax.jit(wrapped.reset)(keys)
    first = state.pipeline_state
    step = jax.jit(wrapped.step)
    action = jnp.tile(env.action_high * 0.5, (8, 1))
    for t in range(1, 6):
        state = step(state, action)
        if t < 5:
            assert not np.any(np.asarray(state.done))
            assert not np.allclose(state.pipeline_state, first)
    assert np.all(np.asarray(state.done) == 1)
    np.testing.assert_array_equal(state.pipeline_state, first)  # auto-reset
    state = step(state, action)
    assert np.all(np.asarray(state.info["steps"]) == 1)


@pytest.mark.parametrize("name", NAMES)
def test_get_environment_returns_env(name):
    env = brax_envs.get_environment("dsrl_" + name)
    assert isinstance(env, envs.ENVIRONMENTS[name])
    tuned = brax_envs.get_environment("dsrl_" + name, horizon=17)
    assert tuned.horizon == 17


def test_step_reads_disturbance_from_info():
    env = envs.make("dubins1")
    state = env.reset(jax.random.PRNGKey(0))
    w = jnp.array([0.3, -0.2, 0.0])
    state.info["disturbance"] = w
    u = jnp.array([0.5, 0.1, 0.2])
    nxt = env.step(state, u)
    np.testing.assert_allclose(nxt.pipeline_state, env.transition(state.pipeline_state, u, w))


def test_step_noise_is_applied_and_reproducible():
    env = envs.make("dubins1", step_noise_std=0.1)
    state = env.reset(jax.random.PRNGKey(0))
    u = jnp.zeros(3)
    a, b = env.step(state, u), env.step(state, u)
    np.testing.assert_array_equal(a.pipeline_state, b.pipeline_state)
    clean = env.transition(state.pipeline_state, u, state.info["disturbance"])
    assert not np.allclose(a.pipeline_state, clean)
    c = env.step(a, u)  # the noise key advances
    assert not np.array_equal(c.info["noise_key"], a.info["noise_key"])


# ---------------------------------------------------------------- differentiability
def _rollout_cost(env, x0, actions, w):
    def body(x, u):
        return env.transition(x, u, w), None

    x_final, _ = jax.lax.scan(body, x0, actions)
    return -env.reward(x_final, actions[-1], x_final)


@pytest.mark.parametrize("name", NAMES)
def test_rollout_gradient_matches_finite_differences(name):
    env = envs.make(name)
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        x0 = jnp.asarray(np.asarray(env.config.start), dtype=jnp.float64)
        lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
        actions = jnp.asarray(lo + (hi - lo) * rng.uniform(0.3, 0.7, size=(50, env.action_size)))
        w = jnp.asarray(rng.normal(scale=0.1, size=env.state_size))
        cost = jax.jit(lambda a, w: _rollout_cost(env, x0, a, w))
        g_a, g_w = jax.grad(cost, argnums=(0, 1))(actions, w)
        assert np.all(np.isfinite(g_a)) and np.all(np.isfinite(g_w))
        eps = 1e-6
        for i in range(env.state_size):
            e = jnp.zeros_like(w).at[i].set(eps)
            fd = (cost(actions, w + e) - cost(actions, w - e)) / (2 * eps)
            np.testing.assert_allclose(g_w[i], fd, rtol=1e-6, atol=1e-8)
        for t, j in [(0, 0), (10, 1), (25, 2), (49, 0)]:
            e = jnp.zeros_like(actions).at[t, j].set(eps)
            fd = (cost(actions + e, w) - cost(actions - e, w)) / (2 * eps)
            np.testing.assert_allclose(g_a[t, j], fd, rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------- not trivially safe
def _greedy_action(name, env, x):
    """A goal-seeking proportional controller that ignores the barrier."""
    goal = jnp.asarray(env.config.goal)
    if name.startswith("dubins"):
        err = goal - x[:2]
        world = 2.0 * err - (x[3:5] * 2.0 if name == "dubins2" else 0.0)
        body = rotation(x[2])[:2, :2].T @ world
        u = jnp.concatenate([body, jnp.zeros(1)])
    else:
        lift = jnp.array([0.0, 0.0, env.config.gravity])
        damping = 2.0 * x[3:6] if name == "quad2" else 0.0
        u = lift + 1.0 * (goal - x[:3]) - damping
    return jnp.clip(u, env.action_low, env.action_high)


@pytest.mark.parametrize("name", NAMES)
def test_greedy_controller_violates_barrier(name):
    env = envs.make(name)
    state = env.reset(jax.random.PRNGKey(0))
    assert float(state.metrics["h_min"]) > 0  # starts safe

    def body(s, _):
        s = env.step(s, _greedy_action(name, env, s.pipeline_state))
        return s, (s.metrics["h_min"], s.metrics["goal_distance"])

    _, (h_min, dist) = jax.lax.scan(body, state, None, length=env.horizon)
    assert float(jnp.min(h_min)) < 0, "the barrier is not in the way of the greedy path"
    assert float(dist[-1]) < float(dist[0]) / 2, "the greedy controller should make progress"


# ---------------------------------------------------------------- bad input
def test_unknown_env_lists_valid_names():
    with pytest.raises(ValueError, match="dubins1, dubins2, quad, quad2"):
        envs.make("cartpole")


def test_unknown_field():
    with pytest.raises(ValueError, match="unknown config field"):
        envs.make("dubins1", speed=3.0)


@pytest.mark.parametrize(
    "name, overrides, match",
    [
        ("dubins1", {"dt": 0.0}, "dt must be"),
        ("dubins1", {"dt": -0.1}, "dt must be"),
        ("dubins1", {"rho": -0.1}, "rho"),
        ("quad", {"cone_half_angle": 0.0}, "cone_half_angle"),
        ("quad", {"cone_half_angle": math.pi / 2}, "cone_half_angle"),
        ("dubins1", {"start": (1.4, 1.5, 0.0)}, "inside obstacle"),
        ("dubins2", {"obstacles": ((0.0, 0.0, 0.3),)}, "inside obstacle"),
        ("quad", {"start": (5.0, 0.0, 4.0)}, "outside"),
        ("dubins1", {"action_low": (1.0, 1.0, 1.0)}, "action_low"),
        ("dubins1", {"start": (0.0, 0.0)}, "start must have length 3"),
        ("quad2", {"kappa": -1.0}, "kappa"),
        ("quad2", {"kappa": (30.0, 1.0)}, "kappa \\* dt must be <= 1"),
        ("dubins2", {"step_penalty_until_goal": "false"}, "must be True or False"),
        ("quad2", {"discrete_time_margin": 1}, "must be True or False"),
    ],
)
def test_invalid_config_values(name, overrides, match):
    with pytest.raises(ValueError, match=match):
        envs.make(name, **overrides)


@pytest.mark.parametrize("name", NAMES)
def test_wrong_action_shape_fails_at_trace_time(name):
    env = envs.make(name)
    state = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=rf"action must have shape \({env.action_size},\)"):
        jax.jit(env.step)(state, jnp.zeros(env.action_size + 1))
    with pytest.raises(ValueError, match="action must have shape"):
        batch = jnp.zeros((2, env.action_size))
        env.transition(state.pipeline_state, batch, jnp.zeros(env.state_size))


def test_quad_cone_apex_below_the_landing_site():
    env = envs.make("quad", cone_apex_depth=0.5)
    np.testing.assert_allclose(env.barriers(jnp.zeros(3)), [0.25], rtol=1e-6)  # goal inside
    np.testing.assert_allclose(env.barriers(jnp.array([0.0, 0.0, -0.5])), [0.0], atol=1e-7)
    assert float(envs.make("quad").barriers(jnp.zeros(3))[0]) == 0.0  # the paper's apex
    with pytest.raises(ValueError, match="cone_apex_depth"):
        envs.make("quad", cone_apex_depth=-0.1)


@pytest.mark.parametrize("name", ["dubins1", "dubins2"])
def test_step_penalty_until_goal_stops_at_the_tolerance(name):
    """The paper's s is a minimum-time cost: with step_penalty_until_goal it is
    charged on steps ending outside the goal tolerance only; without it, on
    every step (a constant under a fixed horizon), as before."""
    always, until = envs.make(name), envs.make(name, step_penalty_until_goal=True)
    goal, tol, s = np.asarray(always.config.goal), always.config.goal_tolerance, 0.1
    x = np.zeros(always.state_size, np.float32)
    u = jnp.zeros(always.action_size)
    for dist, charged in ((0.5 * tol, False), (0.99 * tol, False), (1.01 * tol, True),
                          (3.0, True)):
        x[:2] = goal + dist * np.array([0.6, 0.8])
        xj = jnp.asarray(x)
        r_always, r_until = float(always.reward(xj, u, xj)), float(until.reward(xj, u, xj))
        assert r_until == pytest.approx(r_always + (0.0 if charged else s), abs=1e-6)
    assert until.config.step_penalty == always.config.step_penalty == s


@pytest.mark.parametrize("name", envs.names())
@pytest.mark.parametrize("x64", [False, True], ids=["float32", "x64"])
def test_brax_training_wrappers_scan_over_the_env(name, x64):
    """brax's own training wrappers (episode, auto-reset, vmap) scan over every
    env: reset and step return the same dtypes in float32 and under x64, and
    step keeps the metrics key brax's EvalWrapper adds at reset ('reward')."""
    with jax.enable_x64(x64):
        env = training.EvalWrapper(training.wrap(envs.make(name), episode_length=5))
        state = env.reset(jax.random.split(jax.random.PRNGKey(0), 2))
        assert "reward" in state.metrics
        action = jnp.zeros((2, env.action_size), jnp.float64 if x64 else jnp.float32)

        def body(s, _):
            return env.step(s, action), None

        final, _ = jax.lax.scan(body, state, None, length=7)
        assert "reward" in final.metrics
        for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(final), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape
