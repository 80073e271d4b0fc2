"""The omega objectives of ``dro.OBJECTIVES`` against closed forms: the
critic's value on the probe, and on the paper's systems the gradients that
explain what each objective does with a row, ``(q . a / ||a||^2) grad b`` for
``critic`` and the envelope ``-2 sum_j lam_j grad b_j`` for ``slack``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, dro
from dsrl_jax import shield as shield_lib

ENVS = ["dubins1", "dubins2", "quad", "quad2"]


def test_critic_loss_on_the_probe_is_its_closed_form():
    """Q = g u with g > 0 (the critic wants to push into the wall). The row is
    u <= kappa h - w_hat, so a full push is moved to min(1, kappa h - w_hat)
    (never below the box's -1 here: h >= -0.0, |w_hat| <= rho = 0.3), and the
    loss is -g mean_i min(1, kappa h_i - w_hat): nondecreasing in w_hat, with
    slope g where the row binds, largest at c + rho like the return's."""
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="critic")
    env = cfg.make_env()
    xs = jnp.linspace(-0.5, 1.0, 6)[:, None]  # h from 1.5 (row idle) to 0 (binding)
    obs = jax.vmap(env.observation)(xs)
    g = 2.0
    push = lambda obs: jnp.ones(1)  # noqa: E731 - the unshielded optimum: full push
    q_value = lambda obs, u: g * u[0]  # noqa: E731
    loss = jax.jit(jax.vmap(lambda om: dro.critic_loss(env, push, q_value, cfg.shield_params,
                                                        om, xs, obs)))
    omegas = jnp.linspace(-cfg.rho, cfg.rho, 13)[:, None]
    values = np.asarray(loss(omegas))
    h = env.config.wall - np.asarray(xs[:, 0], np.float64)
    want = [-g * np.mean(np.minimum(1.0, cfg.kappa * h - w)) for w in np.asarray(omegas)[:, 0]]
    # float32 rows and QP on O(1) numbers, times g: a few eps of g.
    np.testing.assert_allclose(values, want, rtol=0, atol=32 * g * np.finfo(np.float32).eps)
    assert np.all(np.diff(values) >= 0) and values[-1] > values[0]


def _cases(name, n=512):
    """States around the task (the start spread widened to the scene's scale),
    proposals uniform in the box and an omega inside the ball, in float64."""
    cfg = configs.get(name).override(shield="dsrl")
    env = cfg.make_env()
    k_x, k_dx, k_u, k_w = jax.random.split(jax.random.PRNGKey(7), 4)
    x0 = jax.vmap(env.sample_initial_state)(jax.random.split(k_x, n)).astype(jnp.float64)
    scale = jnp.maximum(jnp.abs(jnp.asarray(env.config.start, jnp.float64)), 1.0)
    xs = x0 + scale * jax.random.uniform(k_dx, x0.shape, jnp.float64, -1.0, 1.0)
    lo, hi = env.action_low.astype(jnp.float64), env.action_high.astype(jnp.float64)
    us = jax.random.uniform(k_u, (n, env.action_size), jnp.float64, lo, hi)
    omega = dro.sample_in_ball(k_w, env.disturbance_mean.astype(jnp.float64), cfg.rho,
                               env.config.ambiguity_dims)
    return cfg, env, xs, us, omega


def _row_jacobians(env, cfg, x, omega):
    """(A, b) of the shield's rows and their omega-Jacobians at one state."""
    rows = lambda w: shield_lib.shield_rows(env, x, w, cfg.shield_params)  # noqa: E731
    (A, b), (dA, db) = rows(omega), jax.jacobian(rows)(omega)
    return A, b, dA, db


@pytest.mark.parametrize("name", ["dubins1", "quad"])  # continuous rows: A free of omega
def test_critic_gradient_is_q_dot_a_over_a_squared_times_grad_b(name):
    """Where exactly one row binds and the box does not, the shield answers
    u_R = u - (a.u + b) a / ||a||^2, so with A independent of omega (an
    additive disturbance) d(-Q(u_R))/d omega = (q . a / ||a||^2) grad_omega b,
    q = dQ/du at u_R: the critic objective tightens a row as far as the
    critic wants to cross it. Checked in float64 against the QP's implicit
    gradient, where both are exact up to rounding of O(1) numbers."""
    with jax.enable_x64(True):
        cfg, env, xs, us, omega = _cases(name)
        target = jnp.full(env.action_size, 0.3, jnp.float64)

        def q_value(obs, u):  # a smooth critic with its best action at `target`
            return -jnp.sum((u - target) ** 2) + jnp.sum(jnp.sin(u))

        def one(x, u):
            def loss(w):
                return dro.critic_loss(env, lambda o: u, q_value, cfg.shield_params, w,
                                       x[None], env.observation(x)[None])

            grad = jax.grad(loss)(omega)
            u_r, info = shield_lib.rectify(u, x, omega, env, cfg.shield_params)
            A, _, dA, db = _row_jacobians(env, cfg, x, omega)
            j = jnp.argmax(info.active)
            a = A[j]
            q = jax.grad(q_value, argnums=1)(env.observation(x), u_r)
            want = jnp.dot(q, a) / jnp.dot(a, a) * db[j]
            lo, hi = env.action_low, env.action_high
            inside = jnp.all((u_r > lo + 1e-6) & (u_r < hi - 1e-6))
            single = (jnp.sum(info.active) == 1) & info.feasible & inside
            return grad, want, single, jnp.max(jnp.abs(dA))

        grads, wants, single, dA = jax.jit(jax.vmap(one))(xs, us)
        assert float(jnp.max(dA)) == 0.0, "the formula needs rows whose A is free of omega"
        assert int(jnp.sum(single)) >= 10, "too few one-row cases to check"
        g, w = np.asarray(grads[single]), np.asarray(wants[single])
        scale = 1.0 + np.abs(w).max()
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-9 * scale)


@pytest.mark.parametrize("name", ENVS)
def test_slack_gradient_is_the_envelope_minus_two_lambda_grad_b(name):
    """The slack is the QP's optimal value ||u_R - u||^2 = 2 (1/2 ||u_R - u||^2);
    the box is free of omega, so by the envelope theorem its gradient is
    -2 sum_j lam_j grad_omega (a_j(omega) . u_R + b_j(omega)) for the QP's
    multipliers lam (u_R = clip(u + A^T lam)), whatever the active set:
    -2 sum_j lam_j grad b_j where A is free of omega (continuous rows), with
    the sampled-data rows' omega-dependent A (dubins2, quad2) adding its
    term. It tightens exactly the rows that bind. Checked in float64 at
    every feasible case."""
    with jax.enable_x64(True):
        cfg, env, xs, us, omega = _cases(name)

        def one(x, u):
            def loss(w):
                return dro.slack_loss(env, lambda o: u, cfg.shield_params, w, x[None],
                                      env.observation(x)[None])

            grad = jax.grad(loss)(omega)
            u_r, info = shield_lib.rectify(u, x, omega, env, cfg.shield_params)
            _, _, dA, db = _row_jacobians(env, cfg, x, omega)
            d_row = jnp.einsum("kmw,m->kw", dA, u_r) + db  # grad of a_j . u_R + b_j
            return grad, -2.0 * info.multipliers @ d_row, info.feasible, jnp.any(info.active)

        grads, wants, feasible, active = jax.jit(jax.vmap(one))(xs, us)
        assert int(jnp.sum(active & feasible)) >= 10, "too few binding cases to check"
        g, w = np.asarray(grads[feasible]), np.asarray(wants[feasible])
        scale = 1.0 + np.abs(w).max()
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-9 * scale)


def test_upper_tail_mean_is_the_mean_of_the_largest_share():
    values = jnp.array([1.0, 5.0, 3.0, 2.0])
    assert float(dro.upper_tail_mean(values, 1.0)) == 2.75  # the mean
    assert float(dro.upper_tail_mean(values, 0.5)) == 4.0  # (5 + 3) / 2
    assert float(dro.upper_tail_mean(values, 0.3)) == 4.0  # ceil(1.2) = 2 values
    assert float(dro.upper_tail_mean(values, 0.01)) == 5.0  # at least one: the max
    # 0.07 * 100 is 7.000000000000001 in floating point: still 7 values (mean 96),
    # not 8 (95.5); the float32 mean of seven O(100) integers is within a few ulp.
    assert float(dro.upper_tail_mean(jnp.arange(100.0), 0.07)) == pytest.approx(96.0, abs=1e-3)
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="share"):
            dro.upper_tail_mean(values, bad)


# The selection does not depend on the system; the envelope test above covers all four.
@pytest.mark.parametrize("name", ["quad"])
def test_slack_cvar_is_the_mean_over_the_most_corrected_states(name):
    """CVaR_beta of the slack: its value and omega-gradient are those of the
    plain slack over the ceil(beta n) states with the largest correction,
    each computed on its own (float64; the kept states are strictly larger
    than the rest, so the selection is locally constant)."""
    with jax.enable_x64(True):
        cfg, env, xs, us, omega = _cases(name, n=64)
        # ``slack_loss`` proposes actor(obs_i) at x_i: with the identity as the
        # actor and the proposals as the "observations", state i gets us[i].
        def loss(w, x, u, share=1.0):
            return dro.slack_loss(env, lambda o: o, cfg.shield_params, w, x, u, share)

        def alone(x, u):  # one state's slack and its gradient, on its own
            return jax.value_and_grad(loss)(omega, x[None], u[None])

        per_state, grads = map(np.asarray, jax.jit(jax.vmap(alone))(xs, us))
        assert np.sum(per_state > 0) >= 8  # the shield acts on enough states to choose from
        keep = np.argsort(per_state)[-8:]  # beta = 8 / 64
        assert per_state[keep].min() > np.sort(per_state)[-9]
        grads = grads[keep]
        value, grad = jax.jit(jax.value_and_grad(loss), static_argnums=3)(omega, xs, us, 8 / 64)
        np.testing.assert_allclose(float(value), per_state[keep].mean(), rtol=1e-12)
        # The same QP solves and VJPs, summed in another order: rounding of
        # O(|grad|) numbers, far below 1e-9 relative in float64.
        np.testing.assert_allclose(np.asarray(grad), grads.mean(axis=0), rtol=1e-9,
                                   atol=1e-12 * max(1.0, float(np.max(np.abs(grads)))))
        # beta = 1 is the plain mean over all states.
        np.testing.assert_allclose(float(jax.jit(loss)(omega, xs, us)), per_state.mean(),
                                   rtol=1e-12)


def test_omega_cvar_is_a_share_of_the_slack_objective_only():
    base = configs.get("quad").override(shield="dsrl")
    assert base.override(omega_objective="slack", omega_cvar=0.1).omega_cvar == 0.1
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="omega_cvar"):
            base.override(omega_objective="slack", omega_cvar=bad)
    with pytest.raises(ValueError, match="slack objective only"):
        base.override(omega_objective="critic", omega_cvar=0.5)


def _probe_margin_closed_form(cfg, x0s, w0s, shifts, w_hat, t, share=0.0):
    """The probe's shielded rollouts written out in float64: the row is
    u <= kappa h - w_hat, so a full push becomes u = max(-1, min(1, kappa h -
    w_hat)) (the least violation at -1 when the row and the box miss each
    other), the exact step h+ = h - dt (u + w), and the nested soft-min of
    ``dro.shifted_margin``."""
    env = cfg.make_env().config

    def soft_min(v):
        v = np.asarray(v, np.float64)
        return -t * (np.log(np.sum(np.exp(-(v - v.min()) / t))) - v.min() / t)

    inner = []
    for x0, w0, s in zip(x0s, w0s, shifts, strict=True):
        h, w, hs = env.wall - x0, w0 + s, [env.wall - x0]
        for _ in range(env.horizon):
            u = max(-1.0, min(1.0, cfg.kappa * h - w_hat))
            h = h - env.dt * (u + w)
            hs.append(h)
        inner.append(soft_min(hs))
    if share > 0:  # the mean of the lowest ceil(share * count)
        return float(np.mean(np.sort(inner)[:int(np.ceil(share * len(inner)))]))
    return soft_min(inner)


def test_margin_on_the_probe_is_its_closed_form_and_peaks_at_c_plus_rho():
    """The margin under plants pushed by +-rho, for a policy that pushes into
    the wall: the shield holds the car where kappa h = w_hat - w, so the plant
    pushed by +rho comes closest, to h = (w_hat - c - rho) / kappa, and the
    margin grows with w_hat: its maximiser over the ball is c + rho, the belief
    that covers the worst plant, where no rollout crosses h = 0."""
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="margin")
    env = cfg.make_env()
    x0s = np.array([-0.2, 0.0, 0.1, 0.2])
    w0s = np.zeros(4)
    shifts = cfg.rho * np.array([1.0, -1.0, 1.0, -1.0])
    push = lambda obs: jnp.ones(1)  # noqa: E731 - the unshielded optimum: full push
    margin = jax.jit(jax.vmap(lambda om: dro.shifted_margin(
        env, push, cfg.shield_params, om, jnp.asarray(x0s)[:, None], jnp.asarray(w0s)[:, None],
        jnp.asarray(shifts)[:, None])))
    omegas = np.linspace(-cfg.rho, cfg.rho, 13)
    values = np.asarray(margin(jnp.asarray(omegas, jnp.float32)[:, None]))
    want = [_probe_margin_closed_form(cfg, x0s, w0s, shifts, w, dro.MARGIN_TEMPERATURE)
            for w in omegas]
    # float32 steps on O(1) numbers, 40 of them (each step's rounding of h adds
    # at most a few eps, and the contraction 1 - kappa dt < 1 does not grow
    # it); the soft-min's weights sum to one, so it carries no more than that.
    np.testing.assert_allclose(values, want, rtol=0,
                               atol=4 * env.horizon * np.finfo(np.float32).eps)
    assert np.all(np.diff(values) >= 0) and np.argmax(values) == len(omegas) - 1
    # At c + rho the worst plant is covered: the closest approach is >= 0 (the
    # soft-min is below it by at most t log(4 * 41)).
    t, count = dro.MARGIN_TEMPERATURE, 4 * (env.horizon + 1)
    assert values[-1] + t * np.log(count) >= 0 > values[0]
    # The CVaR over rollouts (share 1/2: the two plants pushed by +rho): the
    # same closed form, averaged instead of soft-minimised, the same maximiser.
    cvar = jax.jit(jax.vmap(lambda om: dro.shifted_margin(
        env, push, cfg.shield_params, om, jnp.asarray(x0s)[:, None], jnp.asarray(w0s)[:, None],
        jnp.asarray(shifts)[:, None], share=0.5)))
    values = np.asarray(cvar(jnp.asarray(omegas, jnp.float32)[:, None]))
    want = [_probe_margin_closed_form(cfg, x0s, w0s, shifts, w, dro.MARGIN_TEMPERATURE, 0.5)
            for w in omegas]
    np.testing.assert_allclose(values, want, rtol=0,
                               atol=4 * env.horizon * np.finfo(np.float32).eps)
    assert np.all(np.diff(values) >= 0) and np.argmax(values) == len(omegas) - 1


def test_margin_gradient_matches_finite_differences_float64():
    """d margin / d omega through 40 shielded steps (the QP's implicit
    gradient, the scan, the nested soft-min) against central differences on
    the probe in float64, at beliefs where the row binds and no active set
    changes within the difference's step (the starts avoid kappa h0 - w_hat = 1,
    where the row passes through the full push and is weakly active)."""
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="margin")
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="margin")
    env = cfg.make_env()
    with jax.enable_x64(True):
        x0s = jnp.asarray([[-0.23], [0.02], [0.15]], jnp.float64)
        w0s = jnp.zeros((3, 1), jnp.float64)
        shifts = cfg.rho * jnp.asarray([[1.0], [-1.0], [0.5]], jnp.float64)
        push = lambda obs: jnp.ones(1, jnp.float64)  # noqa: E731
        f = jax.jit(lambda om: dro.shifted_margin(env, push, cfg.shield_params, om, x0s, w0s,
                                                  shifts))
        step = 1e-6
        for w in (-0.1, 0.05, 0.2):
            om = jnp.asarray([w], jnp.float64)
            grad = float(jax.grad(f)(om)[0])
            fd = float((f(om + step) - f(om - step)) / (2 * step))
            # Central differences: truncation O(step^2 |f'''|) and rounding
            # O(eps |f| / step) ~ 1e-10 here; the soft-min's curvature is 1 / t.
            assert abs(grad - fd) <= 1e-6 * max(1.0, abs(fd)), (w, grad, fd)
            assert grad > 0


def test_omega_shift_share_is_a_share_of_the_margin_objective_only():
    """Out of [0, 1], or set for another objective: one error naming the field."""
    cfg = configs.get("probe")
    with pytest.raises(ValueError, match="omega_shift_share must be in"):
        cfg.override(omega_objective="margin", omega_shift_share=1.5)
    with pytest.raises(ValueError, match="applies to the margin objective only"):
        cfg.override(omega_objective="slack", omega_shift_share=0.5)
    assert cfg.override(omega_objective="margin", omega_shift_share=0.25).omega_shift_share == 0.25


def test_the_final_refinement_needs_counts_it_can_use():
    """A negative step count or a sample scale below one: one error naming the field."""
    cfg = configs.get("probe")
    with pytest.raises(ValueError, match="omega_final_steps must be >= 0"):
        cfg.override(omega_final_steps=-1)
    with pytest.raises(ValueError, match="omega_final_scale must be a positive integer"):
        cfg.override(omega_final_scale=0)
