"""The ambiguity ball: eq. proj, the ascent step, the radius estimate, robust rows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsrl_jax import dro, envs, rows

vec = st.lists(st.floats(-10, 10), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(vec, vec, st.floats(0.01, 5.0))
def test_project_ball_is_eq_proj_and_stays_inside(w, c, rho):
    w, c = np.array(w), np.array(c)
    got = np.asarray(dro.project_ball(jnp.asarray(w), jnp.asarray(c), rho))
    expected = c + rho * (w - c) / max(rho, np.linalg.norm(w - c))  # eq. proj
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.linalg.norm(got - c) <= rho * (1 + 1e-5) + 1e-6 * (1 + np.abs(c).max())  # f32


@settings(max_examples=40, deadline=None)
@given(vec, vec, st.floats(0.01, 2.0), st.floats(0.001, 3.0))
def test_ascent_never_leaves_the_ball(w, g, rho, lr):
    c = jnp.zeros(3)
    w0 = dro.project_ball(jnp.asarray(w), c, rho)
    for normalize in (True, False):
        w1 = dro.ascent_step(w0, jnp.asarray(g), c, rho, lr, normalize)
        assert float(jnp.linalg.norm(w1 - c)) <= rho * (1 + 1e-5)


def test_ascent_step_zero_gradient_stays_and_nan_gradient_is_not_hidden():
    c, w = jnp.zeros(3), jnp.array([0.1, -0.2, 0.0])
    np.testing.assert_array_equal(dro.ascent_step(w, jnp.zeros(3), c, 0.5, 0.05), w)
    # A NaN must reach omega (the trainer then stops as diverged), not become
    # a silent zero step as it would under g / max(||g||, eps).
    bad = dro.ascent_step(w, jnp.array([1.0, jnp.nan, 0.0]), c, 0.5, 0.05)
    assert not np.all(np.isfinite(bad))


def test_project_ball_gradient_finite_at_centre():
    g = jax.jacfwd(lambda w: dro.project_ball(w, jnp.zeros(3), 0.5))(jnp.zeros(3))
    np.testing.assert_allclose(g, np.eye(3))


def test_sample_in_ball_respects_dims():
    keys = jax.random.split(jax.random.PRNGKey(0), 500)
    pts = jax.vmap(lambda k: dro.sample_in_ball(k, jnp.zeros(3), 0.4, dims=(0, 1)))(keys)
    assert np.all(np.linalg.norm(pts, axis=1) <= 0.4 + 1e-6)
    np.testing.assert_array_equal(pts[:, 2], 0.0)
    assert np.linalg.norm(pts, axis=1).max() > 0.38


@pytest.mark.parametrize("dims, count", [((0,), 4), ((0, 1), 8), ((3, 4, 5), 16)])
def test_rotated_directions_are_the_fixed_set_turned_by_one_rotation(dims, count):
    """The margin objective's shift directions: unit vectors on ``dims`` only,
    whose Gram matrix is the fixed set's (an orthogonal map keeps every inner
    product, to float32 rounding of O(1) sums), turned differently per key, so
    over many keys they cover the sphere (mean direction near 0)."""
    from dsrl_jax import ball

    n = 6
    base = np.asarray(ball.sphere_directions(n, dims, count), np.float64)
    base = np.resize(base, (count, n))
    fn = jax.jit(jax.vmap(lambda k: ball.rotated_directions(k, n, dims, count)))
    sets = np.asarray(fn(jax.random.split(jax.random.PRNGKey(3), 200)), np.float64)
    others = [i for i in range(n) if i not in dims]
    assert sets.shape == (200, count, n) and np.all(sets[..., others] == 0)
    np.testing.assert_allclose(np.linalg.norm(sets, axis=-1), 1.0, atol=1e-6)
    gram = base @ base.T
    for d in sets[:10]:
        np.testing.assert_allclose(d @ d.T, gram, atol=1e-6)
    assert len({tuple(np.round(d.ravel(), 5)) for d in sets}) > 1
    # 200 sets' first directions: their mean has norm ~ 1 / sqrt(200) for
    # uniform draws; 0.25 is 3.5 of those standard errors.
    assert np.linalg.norm(sets[:, 0].mean(axis=0)) < 0.25


def test_robust_rows_equal_brute_force_minimum_for_degree_one():
    env = envs.make("dubins1")
    rng = np.random.default_rng(0)
    rho = 0.3
    for _ in range(5):
        x = jnp.asarray(rng.uniform(-0.5, 3.0, size=3), jnp.float32)
        centre = jnp.asarray(rng.normal(scale=0.05, size=3), jnp.float32)
        A, b = rows.robust_rows(env, x, centre, 1.0, rho)
        # brute force over the sphere (an affine function's minimum over the
        # ball lies on it) plus interior points
        d = rng.normal(size=(200_000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d[::2] *= rng.uniform(0, 1, size=(100_000, 1)) ** (1 / 3)
        ws = centre + rho * jnp.asarray(d, jnp.float32)
        bs = jax.vmap(lambda w, x=x: rows.constraint_rows(env, x, w, 1.0)[1])(ws)
        assert float(b[0]) <= float(bs.min()) + 1e-5  # a lower bound ...
        assert float(bs.min()) - float(b[0]) < 1e-3 * (1 + abs(float(b[0])))  # ... and tight
        np.testing.assert_allclose(A, rows.constraint_rows(env, x, centre, 1.0)[0])


def test_robust_rows_keep_the_quad_margin_a_lower_bound():
    """With the quad's discretisation margin (not affine in w) the robust row
    must still lower-bound every row of the ball, within its margin's slack."""
    env = envs.make("quad")
    rng = np.random.default_rng(4)
    rho = 0.3
    x = jnp.array([2.0, 1.0, 4.0])
    centre = jnp.array([0.05, -0.02, 0.0])
    _, b = rows.robust_rows(env, x, centre, 1.0, rho)
    d = rng.normal(size=(50_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ws = centre + rho * jnp.asarray(d, jnp.float32)
    bs = jax.vmap(lambda w: rows.constraint_rows(env, x, w, 1.0)[1])(ws)
    assert float(b[0]) <= float(bs.min()) + 1e-5
    # Tight up to the margin's envelope: the margin's widening is its only slack.
    slack = rows.margin(env, x, centre, rho) - rows.margin(env, x, centre)
    assert float(bs.min()) - float(b[0]) <= float(slack[0]) + 1e-3


@pytest.mark.parametrize("dims", [None, (3, 4, 5)], ids=["whole-ball", "forces-only"])
def test_robust_rows_degree_two_is_a_lower_bound(dims):
    env = envs.make("dubins2", ambiguity_dims=dims)
    x = jnp.array([1.0, 0.8, 0.2, 0.5, 0.4, 0.0])
    centre, rho = jnp.zeros(6), 0.3
    _, b = rows.robust_rows(env, x, centre, (1.0, 1.0), rho)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(5000, 6)) * np.asarray(env.ambiguity_mask)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    bs = jax.vmap(lambda w: rows.constraint_rows(env, x, w, (1.0, 1.0))[1])(
        jnp.asarray(rho * d, jnp.float32))
    assert float(b[0]) <= float(bs.min()) + 1e-4
    if dims is not None:  # the restricted set is smaller, so its worst case is milder
        _, b_all = rows.robust_rows(envs.make("dubins2", ambiguity_dims=None), x, centre,
                                   (1.0, 1.0), rho)
        assert float(b_all[0]) < float(b[0]) - 1e-3


def test_robust_rows_restricted_to_ambiguity_dims_equal_brute_force():
    """Degree 1 with the set on w_x only: the exact worst case over a segment."""
    env = envs.make("dubins1", ambiguity_dims=(0,), shift_dims=(0,))
    x = jnp.array([1.2, 0.7, 0.3])
    centre, rho = jnp.array([0.02, -0.01, 0.0]), 0.4
    _, b = rows.robust_rows(env, x, centre, 1.0, rho)
    ts = jnp.linspace(-rho, rho, 2001)
    ws = centre + ts[:, None] * jnp.array([1.0, 0.0, 0.0])
    bs = jax.vmap(lambda w: rows.constraint_rows(env, x, w, 1.0)[1])(ws)
    np.testing.assert_allclose(float(b[0]), float(bs.min()), atol=1e-5)
    _, b_all = rows.robust_rows(envs.make("dubins1"), x, centre, 1.0, rho)
    assert float(b_all[0]) < float(b[0]) - 1e-3  # the whole ball also moves w_y


def test_ambiguity_dims_are_validated():
    for bad in [(), (3,), (0, 0), (0,)]:  # (0,): the shift_dims (0, 1) reach outside
        with pytest.raises(ValueError, match="ambiguity_dims"):
            envs.make("dubins1", ambiguity_dims=bad)
