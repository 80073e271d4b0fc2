"""A disturbance that enters the input matrix: ``quad_gain`` (uncertain thrust
gains), its rows, the robust rows' worst case through the action, and the shield.

The oracles are closed forms of this env written out here (the velocity is
constant over a step, so the step, the row and its worst gains have them) and
the rows evaluated at points of the ball.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, envs, rows, shield
from dsrl_jax.rows import robust

RHO = 0.05
KAPPA = 2.0


def _env(**kw):
    return envs.make("quad_gain", cone_apex_depth=0.5, kappa=KAPPA, **kw)


def _samples(env, count, seed=0):
    """States inside the cone, actions in the box, centres and true gains in
    the ball around them (float64)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.1, 6.0, count)
    radius = rng.uniform(0.0, 1.0, count) * (z + 0.5)  # apex 0.5 below, 45 degrees
    phase = rng.uniform(0, 2 * np.pi, count)
    xs = np.stack([radius * np.cos(phase), radius * np.sin(phase), z], axis=1)
    lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
    us = rng.uniform(lo, hi, (count, 3))
    centres = rng.uniform(-0.02, 0.02, (count, 3))
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ws = centres + RHO * rng.uniform(0, 1, (count, 1)) ** (1 / 3) * d
    return xs, us, centres, ws


def _row_by_hand(env, x, u, w):
    """``2 (M r) . ((1 + w) u - g e_z) + kappa h`` minus the step margin, the
    margin at the gain itself (radius 0)."""
    c = env.config
    r = x - np.array(c.apex)
    m = np.diag([-1 / math.tan(c.cone_half_angle) ** 2] * 2 + [1.0])
    d = (1 + w) * u - np.array([0, 0, c.gravity])
    lo, hi = np.array(c.action_low), np.array(c.action_high)
    reach = np.maximum(np.abs((1 + w) * lo - [0, 0, c.gravity]),
                       np.abs((1 + w) * hi - [0, 0, c.gravity]))
    margin = c.dt / math.tan(c.cone_half_angle) ** 2 * np.sum(reach[:2] ** 2)
    return 2 * (m @ r) @ d + KAPPA * (r @ m @ r) - margin


def test_step_scales_the_thrust_by_the_gain():
    env = _env()
    x, u, w = jnp.array([1.0, -0.5, 3.0]), jnp.array([0.5, -1.0, 9.0]), jnp.array(
        [0.03, -0.02, -0.04])
    expected = x + env.dt * ((1 + w) * u - jnp.array([0, 0, env.config.gravity]))
    np.testing.assert_allclose(env.transition(x, u, w), expected, rtol=1e-6)
    # The brax step reads the episode's gains from the state, as the other envs.
    state = env.reset(jax.random.PRNGKey(0))
    state = state.replace(info={**state.info, "disturbance": w})
    x0 = state.pipeline_state
    np.testing.assert_allclose(env.step(state, u).pipeline_state, env.transition(x0, u, w),
                               rtol=1e-6)


def test_rows_are_the_hand_written_cbf_of_the_scaled_thrust():
    env = _env()
    xs, us, _, ws = _samples(env, 64)
    with jax.enable_x64(True):
        fn = jax.jit(jax.vmap(lambda x, u, w: (lambda A, b: A @ u + b)(
            *rows.constraint_rows(env, x, w, KAPPA))))
        got = np.asarray(fn(jnp.asarray(xs), jnp.asarray(us), jnp.asarray(ws)))
    want = np.array([_row_by_hand(env, x, u, w) for x, u, w in zip(xs, us, ws, strict=True)])
    np.testing.assert_allclose(got[:, 0], want, rtol=1e-12, atol=1e-10)


def test_rows_at_unit_gain_equal_quads():
    """At w = 0 the plant is quad's, so are its rows (margin included)."""
    env, quad = _env(), envs.make("quad", cone_apex_depth=0.5, kappa=KAPPA)
    xs, _, _, _ = _samples(env, 32)
    zero = jnp.zeros(3)
    for x in xs[:8]:
        A, b = rows.constraint_rows(env, jnp.asarray(x, jnp.float32), zero, KAPPA)
        Aq, bq = rows.constraint_rows(quad, jnp.asarray(x, jnp.float32), zero, KAPPA)
        np.testing.assert_array_equal(A, Aq)
        np.testing.assert_array_equal(b, bq)


def _row_at(env, x, u, w):
    A, b = rows.unmargined_rows(env, x, w, KAPPA)
    return (A @ u + b)[0]


def test_worst_case_values_are_the_exact_minimum_over_the_ball():
    """Exact for rows affine in w: equal to the row at the hand-written
    minimiser c - rho g/|g| (g = 2 (M r) * u, the row's w-gradient), and
    never above the row at any of 512 other points of the ball's sphere."""
    env = _env()
    xs, us, centres, _ = _samples(env, 16)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(512, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    m = np.diag([-1 / math.tan(env.config.cone_half_angle) ** 2] * 2 + [1.0])
    with jax.enable_x64(True):
        for x, u, c in zip(xs, us, centres, strict=True):
            x, u, cj = jnp.asarray(x), jnp.asarray(u), jnp.asarray(c)
            exact = float(robust.worst_case_values(env, x, u, cj, KAPPA, RHO)[0])
            margin = float(rows.margin(env, x, cj, RHO, KAPPA)[0])
            g = 2 * (m @ (np.asarray(x) - env.config.apex)) * np.asarray(u)
            w_star = jnp.asarray(c - RHO * g / np.linalg.norm(g))
            np.testing.assert_allclose(exact, float(_row_at(env, x, u, w_star)) - margin,
                                       rtol=1e-12, atol=1e-10)
            others = jax.vmap(lambda w, x=x, u=u: _row_at(env, x, u, w))(
                jnp.asarray(c + RHO * d))
            assert exact <= float(jnp.min(others)) - margin + 1e-10


def test_cube_rows_are_a_proof_for_every_gain_in_the_ball():
    """Where every cube row holds at u, the plant's step under any true gain
    in the ball keeps h(x+) >= (1 - kappa dt) h(x): the rows' own guarantee,
    checked on the step written out by hand."""
    env = _env()
    xs, us, centres, ws = _samples(env, 4000, seed=3)
    with jax.enable_x64(True):
        def check(x, u, c, w):
            A, b = rows.robust_rows(env, x, c, KAPPA, RHO)
            x_next = x + env.dt * ((1 + w) * u - jnp.array([0.0, 0.0, env.config.gravity]))
            h, h_next = env.barriers(x)[0], env.barriers(x_next)[0]
            return jnp.min(A @ u + b), h_next - (1 - KAPPA * env.dt) * h

        held_by, gain = map(np.asarray, jax.jit(jax.vmap(check))(
            *(jnp.asarray(a) for a in (xs, us, centres, ws))))
    held = held_by >= 0
    assert held.sum() > 500 and (~held).sum() > 500  # both cases are exercised
    assert gain[held].min() >= -1e-9


def test_cube_rows_lie_between_the_cone_and_sqrt_d_times_it():
    """min over the cube rows = phi(c, u) - rho ||g||_1 - margin: below the
    exact worst case and above phi - sqrt(3) rho ||g|| - margin."""
    env = _env()
    xs, us, centres, _ = _samples(env, 256, seed=4)
    with jax.enable_x64(True):
        def values(x, u, c):
            A, b = rows.robust_rows(env, x, c, KAPPA, RHO)
            exact = robust.worst_case_values(env, x, u, c, KAPPA, RHO)[0]
            A0, b0 = rows.unmargined_rows(env, x, c, KAPPA)
            margin = rows.margin(env, x, c, RHO, KAPPA)[0]
            g = robust._value_gradient(env, x, c, KAPPA, u)[0]
            loosest = (A0 @ u + b0)[0] - math.sqrt(3) * RHO * jnp.linalg.norm(g) - margin
            return jnp.min(A @ u + b), exact, loosest

        cube, exact, loosest = map(np.asarray, jax.jit(jax.vmap(values))(
            *(jnp.asarray(a) for a in (xs, us, centres))))
    assert np.all(cube <= exact + 1e-9)
    assert np.all(cube >= loosest - 1e-9)


def test_linearised_row_is_the_cones_tangent_at_the_proposal():
    """At the proposal the row equals the exact worst case; at any other
    action it is at least the exact worst case (a tangent of a concave
    function lies above it)."""
    env = _env(robust_inner="linearised")
    xs, us, centres, _ = _samples(env, 128, seed=5)
    others = _samples(env, 128, seed=6)[1]
    with jax.enable_x64(True):
        def values(x, u, c, v):
            A, b = rows.robust_rows(env, x, c, KAPPA, RHO, u_ref=u)
            return ((A @ u + b)[0], robust.worst_case_values(env, x, u, c, KAPPA, RHO)[0],
                    (A @ v + b)[0], robust.worst_case_values(env, x, v, c, KAPPA, RHO)[0])

        at_u, exact_u, at_v, exact_v = map(np.asarray, jax.jit(jax.vmap(values))(
            *(jnp.asarray(a) for a in (xs, us, centres, others))))
    np.testing.assert_allclose(at_u, exact_u, rtol=1e-10, atol=1e-9)
    assert np.all(at_v >= exact_v - 1e-9)


def test_robust_shield_returns_an_action_safe_for_the_whole_ball():
    """float32, as training runs: a feasible robust answer satisfies the
    exact worst case up to the QP's certificate, CERT_EPS (2048) eps of each
    instance's row scale |a|_1 max|u| + |b| (max|u| = 12.81 here)."""
    env = _env()
    xs, us, centres, _ = _samples(env, 512, seed=7)
    params = shield.ShieldParams(mode="robust", kappa=KAPPA, rho=RHO)

    def one(x, u, c):
        u_r, info = shield.rectify(u, x, c, env, params)
        exact = robust.worst_case_values(env, x, u_r, c, KAPPA, RHO)[0]
        scale = jnp.max(jnp.sum(jnp.abs(info.rows_A), axis=1) * 12.81 + jnp.abs(info.rows_b))
        return exact, info.feasible, scale, jnp.any(info.active)

    exact, feasible, scale, active = map(np.asarray, jax.jit(jax.vmap(one))(
        *(jnp.asarray(a, jnp.float32) for a in (xs, us, centres))))
    assert (feasible & active).any()  # the shield moved some actions onto its rows
    tol = 2048 * np.finfo(np.float32).eps * scale
    assert np.all(exact[feasible] >= -tol[feasible])


def test_gradient_through_the_gain_rows_matches_finite_differences():
    """d u_R / d omega flows through the rows' normal a(omega) (the input
    matrix), not only their offset; central differences in float64."""
    env = _env()
    params = shield.ShieldParams(mode="dsrl", kappa=KAPPA, rho=RHO)
    with jax.enable_x64(True):
        x = jnp.array([2.0, 0.3, 2.6])
        u = jnp.array([1.5, 0.2, 7.0])  # pushes outward and down: the row is active
        w = jnp.array([0.01, -0.02, 0.015])
        f = lambda om: shield.rectify(u, x, om, env, params)[0]  # noqa: E731
        _, info = shield.rectify(u, x, w, env, params)
        assert bool(info.active[0])
        jac = jax.jacrev(f)(w)
        h = 1e-6
        fd = jnp.stack([(f(w + h * e) - f(w - h * e)) / (2 * h) for e in jnp.eye(3)], axis=1)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-8)
        assert float(jnp.max(jnp.abs(jac[:, :2]))) > 0  # the lateral gains move u


@pytest.mark.parametrize("field, value", [("robust_inner", "sampled"), ("rho", 0.99)])
def test_bad_gain_config_is_a_clear_error(field, value):
    with pytest.raises(ValueError, match="robust_inner|gains must stay positive"):
        envs.make("quad_gain", **{field: value})


def test_default_config_trains_every_shield():
    """The registered env's tuned config runs through the trainer with every
    shield (2 seeds); dsrl's learned gains stay in the ball and the returns
    are finite."""
    from dsrl_jax import train

    for mode in ("nominal", "dsrl", "robust"):
        cfg = configs.get("quad_gain").override(
            shield=mode, episodes=2, chunk_episodes=2, warmup_steps=32, buffer_capacity=600,
            **{"env.horizon": 30, "ddpg.batch_size": 16, "ddpg.actor_hidden": (16,),
               "ddpg.critic_hidden": (16,)})
        _, metrics = jax.jit(jax.vmap(train.make_train(cfg)))(
            jax.random.split(jax.random.PRNGKey(0), 2))
        omega = np.asarray(metrics["omega"])
        assert np.all(np.linalg.norm(omega, axis=-1) <= RHO * (1 + 1e-5))
        assert np.all(np.isfinite(np.asarray(metrics["return"])))


def test_cube_rows_reach_every_vertexs_minimum_with_half_the_rows():
    """quad_gain's vertical gain is sign-fixed (dphi/dw_z = 2 (M r)_z u_z with
    u_z > 0 on the box), so its four cube rows have the same minimum at every
    action as the rows at all eight vertices of the cube."""
    import itertools

    env = _env()
    assert env.sign_fixed_dims == (2,) and env.config.action_low[2] > 0
    xs, us, centres, _ = _samples(env, 128, seed=8)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    with jax.enable_x64(True):
        signs = jnp.asarray(signs)  # float64, as rho * s must be
        def both(x, u, c):
            A, b = rows.robust_rows(env, x, c, KAPPA, RHO)
            margin = rows.margin(env, x, c, RHO, KAPPA)[0]
            every = jax.vmap(lambda s: _row_at(env, x, u, c + RHO * s))(signs) - margin
            return jnp.min(A @ u + b), jnp.min(every), A.shape[0]

        four, eight, count = jax.jit(jax.vmap(both))(
            *(jnp.asarray(a) for a in (xs, us, centres)))
    assert int(count[0]) == 4
    np.testing.assert_allclose(np.asarray(four), np.asarray(eight), rtol=1e-12, atol=1e-10)
