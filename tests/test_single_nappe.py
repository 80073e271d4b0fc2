"""The closed glide slope (``cone_nappes = 1``): the single-nappe barrier,
quad's sampled-data margin and quad2's sampled-data rows for it, and what it
forbids that the paper's double cone allows."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import envs, rows


def _states(rng, count, cot, z_low=-0.5, z_high=4.0):
    """States around the apex and up the cone, many near its surface and many
    within a step of the apex (where the margin's vertical term applies)."""
    z = np.concatenate([rng.uniform(z_low, z_high, count // 2),
                        rng.uniform(-0.05, 0.3, count - count // 2)])
    radius = np.abs(z) / cot * rng.uniform(0.0, 1.1, count)
    angle = rng.uniform(0, 2 * np.pi, count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)


def test_one_nappe_is_the_cone_above_the_apex_and_unsafe_below_it():
    two = envs.make("quad", cone_nappes=2)
    one = envs.make("quad")
    assert one.config.cone_nappes == 1  # the default: the ground below the apex is unsafe
    rng = np.random.default_rng(0)
    xs = jnp.asarray(_states(rng, 2000, 1.0), jnp.float32)
    h1 = np.asarray(jax.vmap(one.barriers)(xs))[:, 0]
    h2 = np.asarray(jax.vmap(two.barriers)(xs))[:, 0]
    above = np.asarray(xs[:, 2]) >= 0
    np.testing.assert_array_equal(h1[above], h2[above])  # z|z| = z^2 there, bit for bit
    below = np.asarray(xs[:, 2]) < 0
    assert below.sum() > 100 and np.all(h1[below] < 0)
    assert np.any(h2[below] >= 0)  # the paper's lower nappe: "safe" below the apex
    # Continuously differentiable at the apex plane: dh/dz = 2|z| -> 0 from both sides.
    grad = jax.grad(lambda z: one.barriers(jnp.array([0.3, 0.0, z]))[0])
    assert abs(float(grad(1e-4))) <= 2e-4 and abs(float(grad(-1e-4))) <= 2e-4


def test_a_schema_2_quad_config_loads_as_the_double_cone_it_was_trained_with():
    """Schema 2 predates cone_nappes, when every quad barrier was the double
    cone: it migrates to cone_nappes = 2, so stored runs keep loading as what
    they were trained with (and a double-cone quad config equals it)."""
    from dsrl_jax import configs
    from dsrl_jax.experiment import compare

    for name in ("quad", "quad2"):
        now = compare.same_form(configs.get(name).override(**{"env.cone_nappes": 2}))
        old = {**now, "schema": 2,
               "env_config": {k: v for k, v in now["env_config"].items() if k != "cone_nappes"}}
        assert compare.saved_form(old) == now
    d1 = compare.same_form(configs.get("dubins1"))
    assert compare.saved_form({**d1, "schema": 2}) == d1


def test_cone_nappes_is_refused_outside_one_and_two():
    for name in ("quad", "quad2"):
        with pytest.raises(ValueError, match="cone_nappes must be 1 or 2"):
            envs.make(name, cone_nappes=3)


def test_quad2_one_nappe_is_quads_barrier_on_the_position():
    """quad2's default barrier is quad's single-nappe h of its position (one
    barrier, relative degree 2); the double cone alone also admits the lower
    nappe."""
    one, two = envs.make("quad2"), envs.make("quad2", cone_nappes=2)
    assert one.config.cone_nappes == 1 and one.relative_degrees == (2,)
    first_order = envs.make("quad")
    rng = np.random.default_rng(2)
    r = _states(rng, 4000, 1.0, z_low=-3.0)
    xs = jnp.asarray(np.c_[r, rng.normal(size=(4000, 3))], jnp.float32)
    np.testing.assert_array_equal(np.asarray(jax.vmap(one.barriers)(xs)),
                                  np.asarray(jax.vmap(first_order.barriers)(xs[:, :3])))
    below = np.asarray(xs[:, 2]) < 0
    assert below.sum() > 500
    assert (np.asarray(jax.vmap(two.barriers)(xs))[below, 0] >= 0).sum() > 100


def _quad2_near_apex(env, rng, count):
    """quad2 states inside and around the cone, half of them within two steps
    of the apex at descent rates that carry the step across it, with box
    actions (a third at the box's faces)."""
    cot = 1.0 / math.tan(env.config.cone_half_angle)
    z = np.concatenate([rng.uniform(-0.05, 0.6, count // 2), rng.uniform(0.0, 5.0, count // 2)])
    radius = np.abs(z) / cot * rng.uniform(0.0, 1.05, count)
    angle = rng.uniform(0, 2 * np.pi, count)
    r = np.c_[radius * np.cos(angle), radius * np.sin(angle), z] + np.asarray(env.config.apex)
    v = rng.normal(scale=1.0, size=(count, 3))
    v[:, 2] = rng.normal(scale=3.0, size=count)
    lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
    u = rng.uniform(lo, hi, size=(count, 3))
    u = np.where(rng.uniform(size=(count, 3)) < 0.3, np.where(u > 0.5 * (lo + hi), hi, lo), u)
    return np.c_[r, v], u


@pytest.mark.parametrize("kappa,lookahead", [((1.0, 1.0), 0.5), ((1.5, 2.0), 0.0)])
def test_quad2_one_nappe_row_is_a_sampled_data_hocbf_down_to_the_apex(kappa, lookahead):
    """quad2's single-nappe row (robust for a ball of forces) implies for every
    true force in the ball: (1) psi~(x) >= 0 gives h(x+) >= (1 - k1 dt) h(x),
    and (2) a satisfied row gives psi~(x+) >= (1 - k2 dt) psi~(x), on the
    exact step, for states whose step crosses the apex too (where z|z|'s
    second-order term changes sign and the margin's vertical term applies).
    Float64, so both are checked to rounding; half the cases put the row at
    zero (the shield's answer when it is active), where a missing term of the
    margin would show."""
    env = envs.make("quad2", cone_apex_depth=0.5, kappa=kappa, lateral_lookahead=lookahead)
    k1, k2 = kappa
    radius = 0.35
    rng = np.random.default_rng(9)
    n = 8000
    with jax.enable_x64(True):
        xs, us = _quad2_near_apex(env, rng, n)
        centres = np.zeros((n, 6))
        centres[:, 3:] = rng.normal(scale=0.2, size=(n, 3))
        d = rng.normal(size=(n, 3))
        d *= rng.uniform(0, 1, size=(n, 1)) ** (1 / 3) / np.linalg.norm(d, axis=1, keepdims=True)
        true_ws = centres.copy()
        true_ws[:, 3:] += radius * d
        tight = jnp.asarray(rng.uniform(size=n) < 0.5)
        lo, hi = env.action_low.astype(jnp.float64), env.action_high.astype(jnp.float64)

        def check(x, u, centre, w, tight):
            A, b = rows.robust_rows(env, x, centre, kappa, radius)
            # Move u_z onto the row's zero where the box allows it.
            u_tight = u.at[2].set(jnp.clip((1e-9 - b[0] - A[0, :2] @ u[:2]) / A[0, 2],
                                           lo[2], hi[2]))
            u = jnp.where(tight & (A[0, 2] != 0), u_tight, u)
            x_next = env.transition(x, u, w)
            h, h_next = env.barriers(x)[0], env.barriers(x_next)[0]
            psi = rows.sampled_barrier(env, x, centre, radius)
            psi_next = rows.sampled_barrier(env, x_next, centre, radius)
            return (A[0] @ u + b[0], psi, h_next - (1 - k1 * env.dt) * h,
                    psi_next - (1 - k2 * env.dt) * psi)

        row, psi, h_gain, psi_gain = map(np.asarray, jax.jit(jax.vmap(check))(
            jnp.asarray(xs), jnp.asarray(us), jnp.asarray(centres), jnp.asarray(true_ws),
            tight))
    z = xs[:, 2] - env.config.apex[2]
    crossing = z + 2 * env.dt * xs[:, 5] < 0.05  # the coasting steps reach the apex
    held, inside = row >= 0, psi >= 0
    assert held.sum() > 2000 and inside.sum() > 2000
    assert (held & crossing).sum() > 200 and (inside & (z < 0.3)).sum() > 200
    assert (held & (row < 1e-6)).sum() > 500
    assert h_gain[inside].min() >= -1e-9
    assert psi_gain[held].min() >= -1e-9


def test_quad2_one_nappe_float32_rows_match_float64_across_the_apex():
    """The vertical part is written with divided differences of z|z|: no
    float32 cancellation, also for steps that cross the apex."""
    env = envs.make("quad2", cone_apex_depth=0.5)
    rng = np.random.default_rng(6)
    xs, _ = _quad2_near_apex(env, rng, 4000)
    ws = np.c_[np.zeros((4000, 3)), rng.normal(scale=0.1, size=(4000, 3))]
    row_fn = jax.jit(jax.vmap(lambda x, w: rows.constraint_rows(env, x, w, (1.0, 1.0))))
    A32, b32 = row_fn(jnp.asarray(xs, jnp.float32), jnp.asarray(ws, jnp.float32))
    with jax.enable_x64(True):
        A64, b64 = map(np.asarray, row_fn(jnp.asarray(xs), jnp.asarray(ws)))
    # The row's own float32 scale is |b| + |A| |u| (gravity enters both and
    # cancels in A u + b); a few eps of it.
    scale = 1.0 + np.abs(b64) + np.linalg.norm(A64, axis=-1) * np.linalg.norm(
        env.config.action_high)
    assert np.max(np.abs(np.asarray(b32) - b64) / scale) < 2e-6
    np.testing.assert_allclose(np.asarray(A32), A64, rtol=1e-5, atol=1e-5)


def test_quad2_one_nappe_rows_are_the_double_cones_above_the_apex():
    """Where the coasting steps stay above the apex (z_r, z_r + 2 dt d_z >= 0)
    z|z| = z^2 along them, so the rows and psi~ agree with the double cone's
    but for the one-nappe terms: the A_z share of psi~'s corner (in b with
    weight k2) and nothing else."""
    one, two = envs.make("quad2", cone_apex_depth=0.5), envs.make(
        "quad2", cone_apex_depth=0.5, cone_nappes=2)
    rng = np.random.default_rng(8)
    xs, _ = _quad2_near_apex(one, rng, 2000)
    z = xs[:, 2] - one.config.apex[2]
    above = (z >= 0.1) & (z + 2 * one.dt * xs[:, 5] >= 0.1)
    xs = xs[above]
    ws = np.zeros((len(xs), 6))
    k = (1.0, 1.0)
    with jax.enable_x64(True):
        def both(x, w):
            A1, b1 = rows.unmargined_rows(one, x, w, k)
            A2, b2 = rows.unmargined_rows(two, x, w, k)
            psi1 = rows.sampled_barrier(one, x, w)
            psi2 = rows.sampled_barrier(two, x, w)
            return A1 - A2, b1 - b2, psi1 - psi2, rows.margin(one, x, w) - rows.margin(two, x, w)

        dA, db, dpsi, dmargin = map(np.asarray, jax.vmap(both)(jnp.asarray(xs),
                                                               jnp.asarray(ws)))
    np.testing.assert_allclose(dA, 0.0, atol=1e-9)
    np.testing.assert_allclose(db, 0.0, atol=1e-9)
    # The corner's A_z share: dt^3 A_z / 4, A_z = (max |a_z| over the box)^2.
    a_z = max(abs(one.config.action_low[2] - one.config.gravity),
              abs(one.config.action_high[2] - one.config.gravity))
    corner = one.dt**3 * a_z**2 / 4
    np.testing.assert_allclose(dpsi, -corner, rtol=1e-9)
    np.testing.assert_allclose(dmargin, k[1] * corner, rtol=1e-9)


def test_quad2_infeasible_steps_have_finite_omega_gradients():
    """Falling fast just above the apex, often no box action keeps the row:
    the shield returns its least-violation answer, and the gradient of the
    shielded action with respect to omega (what the ascent and the actor's
    update differentiate) stays finite."""
    from dsrl_jax import shield

    env = envs.make("quad2", cone_apex_depth=0.5)
    rng = np.random.default_rng(4)
    n = 64
    z = rng.uniform(0.05, 0.3, n)
    radius = z * rng.uniform(0.0, 0.9, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    r = np.c_[radius * np.cos(angle), radius * np.sin(angle), z] + np.asarray(env.config.apex)
    v = np.c_[rng.normal(scale=1.0, size=(n, 2)), -rng.uniform(3.0, 6.0, n)]
    xs = jnp.asarray(np.c_[r, v], jnp.float32)
    lo, hi = np.asarray(env.action_low), np.asarray(env.action_high)
    us = jnp.asarray(rng.uniform(lo, hi, size=(n, 3)), jnp.float32)
    omega = jnp.zeros((6,), jnp.float32)
    params = shield.ShieldParams(mode="dsrl", kappa=env.config.kappa)

    def shielded(w, x, u):
        return shield.rectify(u, x, w, env, params)

    _, info = jax.vmap(shielded, in_axes=(None, 0, 0))(omega, xs, us)
    infeasible = ~np.asarray(info.feasible)
    assert infeasible.sum() >= n // 4
    grads = np.asarray(jax.vmap(jax.jacrev(lambda w, x, u: shielded(w, x, u)[0]),
                                in_axes=(None, 0, 0))(omega, xs, us))
    assert grads.shape == (n, 3, 6) and np.all(np.isfinite(grads))
    assert np.any(np.abs(grads[infeasible]) > 0)  # omega reaches the answer


@pytest.mark.parametrize("dt", [0.05, 0.1])
def test_a_satisfied_row_keeps_h_on_the_sampled_plant_down_to_the_apex(dt):
    """A satisfied row must imply h(x+) >= (1 - k dt) h(x) on the real step, for
    states within a step of the apex too (z|z|'s second-order term is
    negative only there, and the margin's vertical term covers it); and no
    step that satisfies its row leaves h >= 0 for h < 0, i.e. goes below the
    apex. Float64, so the implication is checked to rounding."""
    env = envs.make("quad", cone_nappes=1, dt=dt)
    cot = 1.0 / math.tan(env.config.cone_half_angle)
    rng = np.random.default_rng(5)
    kappa = 1.0
    with jax.enable_x64(True):
        n = 12000
        xs = _states(rng, n, cot, z_low=0.0)
        lo, hi = np.asarray(env.config.action_low), np.asarray(env.config.action_high)
        us = rng.uniform(lo, hi, size=(n, 3))
        ws = rng.normal(scale=0.1, size=(n, 3))

        def check(x, u, w):
            A, b = rows.constraint_rows(env, x, w, kappa)
            x_next = env.transition(x, u, w)
            h, h_next = env.barriers(x)[0], env.barriers(x_next)[0]
            return A[0] @ u + b[0], h_next - (1 - kappa * env.dt) * h, h, h_next

        row, slack, h, h_next = (np.asarray(a) for a in jax.vmap(check)(
            jnp.asarray(xs), jnp.asarray(us), jnp.asarray(ws)))
    held = (row >= 0) & (h >= 0)
    near = held & (xs[:, 2] < dt * 3.5)  # within a step of the apex (|d_z| <= 3 + |w|)
    assert held.sum() > 1000 and near.sum() > 50
    assert slack[held].min() >= -1e-9
    assert h_next[held].min() >= -1e-9
