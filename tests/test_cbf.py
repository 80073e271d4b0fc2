"""CBF/HOCBF rows by autodiff against hand-derived formulas and finite differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import envs, rows

NAMES = ("dubins1", "dubins2", "quad", "quad2")


def _rot2(theta):
    """First two rows of R(theta) in eq. dubinskinematics."""
    return np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0]])


def hand_rows(name, env, x, w, k1, k2):
    """Rows derived on paper for each env (one barrier)."""
    if name in ("dubins1", "dubins2"):
        (cx, cy, r), = env.config.obstacles
        d = x[:2] - np.array([cx, cy])
        h = d @ d - r**2
        if name == "dubins1":  # h' = 2 d . (R u + w_p)
            return 2 * d @ _rot2(x[2]), 2 * d @ w[:2] + k1 * h
        v = x[3:5] + w[:2]  # p' = v + w_p
        psi1 = 2 * d @ v + k1 * h
        # psi1' = (2 v + 2 k1 d) . p' + 2 d . v', v' = R u + w_v
        a = 2 * d @ _rot2(x[2])
        b = (2 * v + 2 * k1 * d) @ v + 2 * d @ w[3:5] + k2 * psi1
        return a, b
    cot2 = 1.0 / math.tan(env.config.cone_half_angle) ** 2
    M = np.diag([-cot2, -cot2, 1.0])
    p = x[:3]
    grav = np.array([0, 0, -env.config.gravity])
    h = p @ M @ p
    if name == "quad":  # h' = 2 M p . (v - g e_z + w)
        return 2 * M @ p, 2 * M @ p @ (grav + w) + k1 * h
    vel = x[3:6] + w[:3]
    psi1 = 2 * (M @ p) @ vel + k1 * h
    a = 2 * M @ p
    b = (2 * M @ vel + 2 * k1 * M @ p) @ vel + 2 * (M @ p) @ (grav + w[3:6]) + k2 * psi1
    return a, b


def _random_state(env, rng):
    x = np.asarray(env.config.start, dtype=np.float64) + rng.normal(scale=0.5, size=env.state_size)
    return x


@pytest.mark.parametrize("name", NAMES)
def test_rows_have_a_finite_omega_jacobian_at_a_zero_disturbance(name):
    """The omega ascent and the robust rows differentiate the rows in omega at
    the prior's mean, whose components are 0. dubins2's margin once took
    linalg.norm of the zero force there (NaN gradient), which froze the
    ascent whenever the ball left the forces out."""
    env = envs.make(name)
    rng = np.random.default_rng(3)
    xs = jnp.asarray(np.stack([_random_state(env, rng) for _ in range(16)]), jnp.float32)
    zero = jnp.zeros(env.state_size)
    kappa = env.config.kappa
    jac = jax.jit(jax.vmap(jax.jacrev(lambda w, x: rows.constraint_rows(env, x, w, kappa)[1]),
                           in_axes=(None, 0)))(zero, xs)
    fwd = jax.jit(jax.vmap(jax.jacfwd(lambda w, x: rows.constraint_rows(env, x, w, kappa)[1]),
                           in_axes=(None, 0)))(zero, xs)
    assert np.all(np.isfinite(jac)) and np.all(np.isfinite(fwd))
    np.testing.assert_allclose(jac, fwd, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_rows_match_hand_derivation(name):
    env = envs.make(name)
    rng = np.random.default_rng(0)
    k1, k2 = 0.7, 1.9
    cases = [(_random_state(env, rng), rng.normal(scale=0.3, size=env.state_size))
             for _ in range(20)]
    xs, ws = (np.stack(c) for c in zip(*cases, strict=True))
    with jax.enable_x64(True):
        As, bs = jax.jit(jax.vmap(lambda x, w: rows.constraint_rows(
            env, x, w, (k1, k2), discretisation=False)))(jnp.asarray(xs), jnp.asarray(ws))
        for x, w, A, b in zip(xs, ws, np.asarray(As), np.asarray(bs), strict=True):
            a_ref, b_ref = hand_rows(name, env, x, w, k1, k2)
            np.testing.assert_allclose(A[0], a_ref, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(b[0], b_ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["dubins2", "quad2"])
def test_relative_degree_two_really_has_no_direct_input(name):
    env = envs.make(name)
    x = jnp.asarray(env.config.start) + 0.3
    _, g = env.dynamics(x)
    np.testing.assert_allclose(jax.jacfwd(env.barriers)(x) @ g, 0.0, atol=1e-6)


def _central_jacobian(fn, z, eps=1e-6):
    cols = []
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = eps
        cols.append((np.asarray(fn(z + e)) - np.asarray(fn(z - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("name", NAMES)
def test_row_derivatives_match_finite_differences(name):
    env = envs.make(name)
    rng = np.random.default_rng(1)
    kappa = (0.8, 1.3)
    with jax.enable_x64(True):
        x, w = _random_state(env, rng), rng.normal(scale=0.3, size=env.state_size)
        rows_b = jax.jit(lambda x_, w_: rows.constraint_rows(env, x_, w_, kappa)[1])
        rows_a = jax.jit(lambda x_: rows.constraint_rows(env, x_, jnp.asarray(w), kappa)[0])
        db_dw = jax.jacfwd(rows_b, argnums=1)(x, w)
        db_dx = jax.jacrev(rows_b, argnums=0)(x, w)
        dA_dx = jax.jacfwd(rows_a)(x)
        np.testing.assert_allclose(db_dw, _central_jacobian(lambda z: rows_b(x, z), w), atol=1e-7)
        np.testing.assert_allclose(db_dx, _central_jacobian(lambda z: rows_b(z, w), x), atol=1e-6)
        np.testing.assert_allclose(dA_dx, _central_jacobian(rows_a, x), atol=1e-6)


def test_scalar_kappa_equals_equal_pair():
    env = envs.make("dubins2")
    x, w = jnp.asarray(env.config.start) + 0.2, jnp.full(6, 0.1)
    A1, b1 = rows.constraint_rows(env, x, w, 1.5)
    A2, b2 = rows.constraint_rows(env, x, w, (1.5, 1.5))
    np.testing.assert_allclose(A1, A2)
    np.testing.assert_allclose(b1, b2)


def test_many_obstacles_give_one_row_each():
    obstacles = ((1.5, 1.5, 0.5), (2.5, 0.5, 0.3), (0.5, 2.5, 0.4))
    env = envs.make("dubins1", obstacles=obstacles)
    x = jnp.array([1.0, 0.5, 0.3])
    A, b = rows.constraint_rows(env, x, jnp.zeros(3), 1.0)
    assert A.shape == (3, 3) and b.shape == (3,)
    for j, ob in enumerate(obstacles):
        single = envs.make("dubins1", obstacles=(ob,))
        Aj, bj = rows.constraint_rows(single, x, jnp.zeros(3), 1.0)
        np.testing.assert_allclose(A[j], Aj[0], rtol=1e-6)
        np.testing.assert_allclose(b[j], bj[0], rtol=1e-6)


@pytest.mark.parametrize("transform", [jax.jit, lambda f: f], ids=["jit", "plain"])
@pytest.mark.parametrize("name", NAMES)
def test_jit_vmap_grad_compose(name, transform):
    env = envs.make(name)
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    xs = jax.vmap(env.sample_initial_state)(keys)
    ws = jax.vmap(env.sample_disturbance)(keys)
    row_fn = transform(jax.vmap(lambda x, w: rows.constraint_rows(env, x, w, env.config.kappa)))
    A, b = row_fn(xs, ws)
    for i in (0, 7):
        Ai, bi = rows.constraint_rows(env, xs[i], ws[i], env.config.kappa)
        np.testing.assert_allclose(A[i], Ai, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(b[i], bi, rtol=1e-5, atol=1e-4)
    grad_fn = transform(jax.grad(lambda w: rows.constraint_rows(env, xs[0], w, 1.0)[1].sum()))
    assert np.all(np.isfinite(grad_fn(ws[0])))


def test_bad_shapes_and_kappa():
    env = envs.make("dubins1")
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        rows.constraint_rows(env, jnp.zeros(4), jnp.zeros(3), 1.0)
    with pytest.raises(ValueError, match="kappa"):
        rows.constraint_rows(env, jnp.zeros(3), jnp.zeros(3), (1.0, 2.0, 3.0))


def _cone_states(env, rng, count):
    """States inside the cone, many of them close to its surface."""
    c = env.config
    cot = 1.0 / math.tan(c.cone_half_angle)
    z = rng.uniform(0.2, 6.0, size=count)
    radius = z / cot * rng.uniform(0.7, 1.0, size=count)
    angle = rng.uniform(0, 2 * np.pi, size=count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)


def test_quad_margin_is_the_stated_bound():
    env = envs.make("quad", action_low=(-2.0, -1.0, 7.0), action_high=(1.5, 2.5, 12.0),
                    cone_half_angle=0.8, dt=0.04)
    w = jnp.array([0.3, -0.2, 0.1])
    cot2 = 1.0 / math.tan(0.8) ** 2
    reach_x, reach_y = max(abs(-2.0 + 0.3), abs(1.5 + 0.3)), max(abs(-1.0 - 0.2), abs(2.5 - 0.2))
    expected = 0.04 * cot2 * (reach_x**2 + reach_y**2)
    x = jnp.array([1.0, 0.5, 4.0])
    np.testing.assert_allclose(rows.margin(env, x, w), [expected], rtol=1e-6)
    widened = 0.04 * cot2 * ((reach_x + 0.1) ** 2 + (reach_y + 0.1) ** 2)
    np.testing.assert_allclose(rows.margin(env, x, w, 0.1), [widened], rtol=1e-6)
    _, b = rows.constraint_rows(env, x, w, 1.0)
    _, b_cont = rows.constraint_rows(env, x, w, 1.0, discretisation=False)
    np.testing.assert_allclose(b_cont - b, [expected], rtol=1e-5)
    off = envs.make("quad", discrete_time_margin=False)
    np.testing.assert_allclose(rows.margin(off, x, w), [0.0])


@pytest.mark.parametrize("margin", [True, False])
def test_quad_rows_give_discrete_time_safety_only_with_the_margin(margin):
    """A satisfied row must imply h(x+) >= (1 - k dt) h(x) for the real step.

    Without the margin the continuous-time row is not enough (this is what
    let trained quads graze h < 0); with it the implication is exact.
    """
    env = envs.make("quad", discrete_time_margin=margin, dt=0.1)
    rng = np.random.default_rng(3)
    kappa = 1.0
    with jax.enable_x64(True):
        xs = _cone_states(env, rng, 4000)
        lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
        us = rng.uniform(lo, hi, size=(4000, 3))
        ws = rng.normal(scale=0.1, size=(4000, 3))

        def check(x, u, w):
            A, b = rows.constraint_rows(env, x, w, kappa)
            x_next = env.transition(x, u, w)
            slack = env.barriers(x_next)[0] - (1 - kappa * env.dt) * env.barriers(x)[0]
            return A[0] @ u + b[0], slack

        row, slack = jax.jit(jax.vmap(check))(jnp.asarray(xs), jnp.asarray(us), jnp.asarray(ws))
        held = np.asarray(row) >= 0
        assert held.sum() > 1000
        worst = float(np.asarray(slack)[held].min())
    if margin:
        assert worst >= -1e-9
    else:
        assert worst < -1e-3


def _step_gains(env, xs, us, ws, kappa):
    """Per case and barrier (N, k): the row A u + b, psi~(x), and the two
    implications' slacks h(x+) - (1 - k1 dt) h(x), psi~(x+) - (1 - k2 dt) psi~(x)
    on the env's own step."""
    k1, k2 = kappa

    def check(x, u, w):
        A, b = rows.constraint_rows(env, x, w, kappa)
        x_next = env.transition(x, u, w)
        h, h_next = env.barriers(x), env.barriers(x_next)
        psi = jnp.atleast_1d(rows.sampled_barrier(env, x, w))
        psi_next = jnp.atleast_1d(rows.sampled_barrier(env, x_next, w))
        return (A @ u + b, psi, h_next - (1 - k1 * env.dt) * h,
                psi_next - (1 - k2 * env.dt) * psi)

    return tuple(map(np.asarray, jax.jit(jax.vmap(check))(xs, us, ws)))


def _assert_robust_rows_hold(env, xs, us, centres, true_ws, kappa, radius):
    """The first barrier's robust row (for the ball around each centre) keeps
    psi~ built for the ball, and psi~ >= 0 keeps h, under the true ws."""

    def check(x, u, centre, w):
        A, b = rows.robust_rows(env, x, centre, kappa, radius)
        x_next = env.transition(x, u, w)
        psi = jnp.atleast_1d(rows.sampled_barrier(env, x, centre, radius))[0]
        psi_next = jnp.atleast_1d(rows.sampled_barrier(env, x_next, centre, radius))[0]
        h_gain = env.barriers(x_next)[0] - (1 - env.dt) * env.barriers(x)[0]
        return A[0] @ u + b[0], psi, h_gain, psi_next - (1 - env.dt) * psi

    gains = jax.jit(jax.vmap(check))(xs, us, centres, true_ws)
    row, psi, h_gain, psi_gain = map(np.asarray, gains)
    held, inside = row >= 0, psi >= 0
    assert held.sum() > 500 and inside.sum() > 500
    assert psi_gain[held].min() >= -1e-9
    assert h_gain[inside].min() >= -1e-9


def _assert_float32_rows_match_float64(env, xs, ws):
    """The hand-expanded rows lose nothing to cancellation in float32. b may
    cancel against A u (quad2's gravity enters both), so the row's own float32
    scale is |b| + |A| |u|; the rows stay within a few eps of it."""
    row_fn = jax.jit(jax.vmap(lambda x, w: rows.constraint_rows(env, x, w, (1.0, 1.0))))
    A32, b32 = row_fn(xs.astype(jnp.float32), ws.astype(jnp.float32))
    with jax.enable_x64(True):
        A64, b64 = row_fn(jnp.asarray(np.asarray(xs), jnp.float64),
                        jnp.asarray(np.asarray(ws), jnp.float64))
        A64, b64 = np.asarray(A64), np.asarray(b64)
    u_size = float(np.linalg.norm(env.config.action_high))
    scale = 1.0 + np.abs(b64) + np.linalg.norm(A64, axis=-1) * u_size
    assert np.max(np.abs(np.asarray(b32) - b64) / scale) < 2e-6
    np.testing.assert_allclose(np.asarray(A32), A64, rtol=1e-5, atol=1e-5)


def _quad2_cases(env, rng, count, w_scale=0.1):
    """Double-integrator states near the cone's surface, box actions, disturbances."""
    r = _cone_states(env, rng, count) + np.asarray(env.config.apex)
    v = rng.normal(scale=2.0, size=(count, 3))
    lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
    u = rng.uniform(lo, hi, size=(count, 3))
    w = rng.normal(scale=w_scale, size=(count, 6))
    return jnp.asarray(np.c_[r, v]), jnp.asarray(u), jnp.asarray(w)


@pytest.mark.parametrize("sampled,lookahead", [(True, 0.0), (True, 0.6), (False, 0.0)],
                         ids=["sampled-data", "sampled-data-lookahead", "continuous"])
def test_quad2_rows_keep_the_sampled_plant_safe(sampled, lookahead):
    """The two implications that make quad2's row a discrete-time HOCBF.

    (1) psi~(x) >= 0 implies h(x+) >= (1 - k1 dt) h(x) for every box action;
    (2) a satisfied row implies psi~(x+) >= (1 - k2 dt) psi~(x). Both on the
    real RK4 step (exact for the double integrator), with w on all six
    components. The paper's continuous-time row does not give (2).
    """
    env = envs.make("quad2", discrete_time_margin=sampled, cone_apex_depth=0.5,
                    kappa=(1.5, 2.0), lateral_lookahead=lookahead)
    k1, k2 = 1.5, 2.0
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        xs, us, ws = _quad2_cases(env, rng, 6000)

        row, psi, h_gain, psi_gain = _step_gains(env, xs, us, ws, (k1, k2))
    inside, held = psi >= 0, row >= 0
    assert inside.sum() > 1000 and held.sum() > 1000
    assert h_gain[inside].min() >= -1e-9  # (1) does not depend on the row
    if sampled:
        assert psi_gain[held].min() >= -1e-9
        # The row is a lower bound of the change, and a tight one: dt * row
        # misses psi~'s actual change by the margin's slack only.
        gap = psi_gain[held] - env.dt * row[held]
        assert gap.min() >= -1e-9 and np.median(gap) < 0.02
    else:
        assert psi_gain[held].min() < -1e-2


def test_quad2_robust_rows_hold_for_every_force_in_the_ball():
    """The robust row, written for the ball's worst force, keeps psi~ (built
    with the ball's acceleration bound) decreasing at most geometrically for
    every true force within the radius (forces only: quad2's ambiguity set)."""

    env = envs.make("quad2", cone_apex_depth=0.5, lateral_lookahead=0.5)
    k, radius = (1.0, 1.0), 0.4
    rng = np.random.default_rng(11)
    with jax.enable_x64(True):
        xs, us, centres = _quad2_cases(env, rng, 3000, w_scale=0.0)
        centres = centres.at[:, 3:].set(jnp.asarray(rng.normal(scale=0.2, size=(3000, 3))))
        # Half the true forces uniform in the ball, half at the row's own worst
        # point (-radius along its a-coefficient), with box-corner actions.
        d = rng.normal(size=(3000, 3))
        d *= rng.uniform(0, 1, size=(3000, 1)) ** (1 / 3) / np.linalg.norm(d, axis=1,
                                                                          keepdims=True)
        A0 = jax.jit(jax.vmap(lambda x, c: rows.robust_rows(env, x, c, k, radius)[0][0]))(
            xs, centres)
        worst = -np.asarray(A0) / np.linalg.norm(np.asarray(A0), axis=1, keepdims=True)
        d[1500:] = worst[1500:]
        lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
        corners = np.where(rng.uniform(size=(1500, 3)) < 0.5, lo, hi)
        us = us.at[1500:].set(jnp.asarray(corners))
        true_ws = centres.at[:, 3:].add(radius * jnp.asarray(d))

        _assert_robust_rows_hold(env, xs, us, centres, true_ws, k, radius)


def test_quad2_sampled_rows_float32_match_float64():
    """The hand-expanded row loses nothing to cancellation in float32."""
    env = envs.make("quad2", cone_apex_depth=0.5)
    rng = np.random.default_rng(5)
    xs, _, ws = _quad2_cases(env, rng, 2000)
    _assert_float32_rows_match_float64(env, xs, ws)


TWO_DISCS = ((1.5, 1.5, 0.5), (2.4, 0.9, 0.3))


def _dubins2_cases(env, rng, count, w_scale=0.1, turn_scale=1.5):
    """Second-order car states near either disc, turning, with box actions."""
    discs = np.asarray(env.config.obstacles)
    which = discs[rng.integers(len(discs), size=count)]
    angle = rng.uniform(0, 2 * np.pi, count)
    dist = which[:, 2] + rng.exponential(0.3, count)
    p = which[:, :2] + dist[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    theta = rng.uniform(-np.pi, np.pi, count)
    v = rng.normal(scale=1.0, size=(count, 2))
    turn = rng.normal(scale=turn_scale, size=count)
    lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
    u = rng.uniform(lo, hi, size=(count, 3))
    w = rng.normal(scale=w_scale, size=(count, 6))
    return jnp.asarray(np.c_[p, theta, v, turn]), jnp.asarray(u), jnp.asarray(w)


@pytest.mark.parametrize("sampled,dt", [(True, 0.05), (True, 0.1), (False, 0.05)],
                         ids=["sampled-data", "sampled-data-dt0.1", "continuous"])
def test_dubins2_rows_keep_the_sampled_plant_safe(sampled, dt):
    """dubins2's rows as a discrete-time HOCBF, per disc, on the RK4 step:
    (1) psi~(x) >= 0 implies h(x+) >= (1 - k1 dt) h(x) for every box action,
    (2) a satisfied row implies psi~(x+) >= (1 - k2 dt) psi~(x), with the car
    turning during the step and w on all six components. The paper's
    continuous-time rows do not give (2)."""
    env = envs.make("dubins2", discrete_time_margin=sampled, kappa=(1.5, 2.0),
                    obstacles=TWO_DISCS, dt=dt)
    k1, k2 = 1.5, 2.0
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        # Half of the states turn fast (|turn rate| ~ 5 rad/s), where the
        # rotation terms of the margin dominate.
        xs, us, ws = _dubins2_cases(env, rng, 4000)
        fast = _dubins2_cases(env, rng, 4000, turn_scale=5.0)
        xs, us, ws = (jnp.concatenate([a, b]) for a, b in zip((xs, us, ws), fast, strict=True))

        row, psi, h_gain, psi_gain = _step_gains(env, xs, us, ws, (k1, k2))
    inside, held = psi >= 0, row >= 0
    assert inside[:, 1].sum() > 1000 and held[:, 1].sum() > 1000  # the second disc too
    assert h_gain[inside].min() >= -1e-9
    if sampled:
        assert psi_gain[held].min() >= -1e-9
        gap = psi_gain[held] - env.dt * row[held]
        assert gap.min() >= -1e-9 and np.median(gap) < 0.4 * dt  # slack grows with dt
    else:
        assert psi_gain[held].min() < -1e-3


def test_dubins2_robust_rows_hold_for_every_force_in_the_ball():
    """The robust row keeps psi~ (built for the ball) decreasing at most
    geometrically for every true force within the radius, including the
    row's own worst force with box-corner actions."""

    env = envs.make("dubins2")
    k, radius = (1.0, 1.0), 0.5
    rng = np.random.default_rng(11)
    with jax.enable_x64(True):
        xs, us, centres = _dubins2_cases(env, rng, 4000, w_scale=0.0)
        centres = centres.at[:, 3:].set(jnp.asarray(rng.normal(scale=0.2, size=(4000, 3))))
        d = rng.normal(size=(4000, 3))
        d *= rng.uniform(0, 1, size=(4000, 1)) ** (1 / 3) / np.linalg.norm(d, axis=1,
                                                                          keepdims=True)
        # The row's worst force is -radius along its w_v coefficient (b is affine in w_v).
        grad_b = jax.jit(jax.vmap(jax.grad(
            lambda w, x: rows.unmargined_rows(env, x, w, k)[1][0])))(centres, xs)
        worst = -np.asarray(grad_b)[:, 3:]
        worst /= np.maximum(np.linalg.norm(worst, axis=1, keepdims=True), 1e-12)
        d[2000:] = worst[2000:]
        lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
        us = us.at[2000:].set(jnp.asarray(np.where(rng.uniform(size=(2000, 3)) < 0.5, lo, hi)))
        true_ws = centres.at[:, 3:].add(radius * jnp.asarray(d))

        _assert_robust_rows_hold(env, xs, us, centres, true_ws, k, radius)


def test_dubins2_sampled_rows_float32_match_float64():
    env = envs.make("dubins2", obstacles=TWO_DISCS)
    rng = np.random.default_rng(5)
    xs, _, ws = _dubins2_cases(env, rng, 2000)
    _assert_float32_rows_match_float64(env, xs, ws)
