"""End to end on the closed-form probe (``dsrl_jax.envs.probe``): the whole
pipeline, env -> rows -> QP -> step -> buffer -> update -> omega ascent,
trained through ``make_train`` in seconds, checked against the probe's
analytic answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsrl_jax import configs, dro, make_actor, make_train, rollout, train
from dsrl_jax.experiment import runner

SEEDS = 2


@pytest.fixture(scope="module")
def trained():
    out = {}
    for name, mode, objective in (("nominal", "nominal", "return"), ("dsrl", "dsrl", "return"),
                                  ("slack", "dsrl", "slack"), ("margin", "dsrl", "margin")):
        cfg = configs.get("probe").override(shield=mode, omega_objective=objective)
        state, metrics = jax.jit(jax.vmap(make_train(cfg)))(runner.seed_keys(0, SEEDS))
        out[name] = (cfg, state, jax.device_get(metrics))
    return out


def test_the_loss_grows_with_the_assumed_push_so_its_maximum_is_c_plus_rho():
    """For a policy that pushes into the wall, paper eq. loss is nondecreasing
    in omega over the ball (a larger assumed push stops the car further from
    the goal): its maximiser is c + rho, the target the ascent must reach."""
    cfg = configs.get("probe").override(shield="dsrl")
    env = cfg.make_env()
    x0s = jnp.linspace(-0.2, 0.2, 4)[:, None]
    w0s = jnp.zeros((4, 1))
    push = lambda obs: jnp.ones(1)  # noqa: E731 - the unshielded optimum: full push
    loss = jax.jit(jax.vmap(lambda om: dro.return_loss(env, push, cfg.shield_params,
                                                        cfg.ddpg.gamma, om, x0s, w0s)))
    omegas = jnp.linspace(-cfg.rho, cfg.rho, 13)[:, None]
    values = np.asarray(loss(omegas))
    assert np.all(np.diff(values) >= 0) and values[-1] > values[0]


def test_the_shields_correction_grows_with_the_assumed_push_to_its_closed_form():
    """slack_loss on the probe: the row is u <= kappa h - w_hat, so a full push
    u = 1 at h = wall - x is moved to min(1, kappa h - w_hat) (feasible while
    kappa h - w_hat >= -1, true here), a squared correction of
    max(0, 1 - kappa h + w_hat)^2: nondecreasing in w_hat, largest at c + rho,
    the same worst case as the return's."""
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="slack")
    env = cfg.make_env()
    xs = jnp.linspace(0.7, 1.0, 4)[:, None]
    obs = jax.vmap(env.observation)(xs)
    push = lambda obs: jnp.ones(1)  # noqa: E731 - the unshielded optimum: full push
    loss = jax.jit(jax.vmap(lambda om: dro.slack_loss(env, push, cfg.shield_params, om, xs,
                                                       obs)))
    omegas = jnp.linspace(-cfg.rho, cfg.rho, 13)[:, None]
    values = np.asarray(loss(omegas))
    h = env.config.wall - np.asarray(xs[:, 0], np.float64)
    want = [np.mean(np.maximum(0.0, 1.0 - cfg.kappa * h + w) ** 2) for w in np.asarray(omegas)]
    # float32 rows and QP on O(1) numbers: a few eps of the O(1) correction.
    np.testing.assert_allclose(values, want, rtol=0, atol=32 * np.finfo(np.float32).eps)
    assert np.all(np.diff(values) >= 0) and values[-1] > values[0]


@pytest.mark.parametrize("name", ["dsrl", "slack", "margin"])
def test_omega_reaches_the_analytic_worst_case(trained, name):
    cfg, state, metrics = trained[name]
    center = cfg.make_env().disturbance_mean
    # The normalised ascent moves 0.05 per episode, so from anywhere in the
    # ball (diameter 0.6) it needs at most 12 episodes once the shield acts;
    # after 40 episodes omega is on the boundary at c + rho, up to float32
    # rounding of the projection (|omega| ~ 0.3, eps 1.2e-7).
    np.testing.assert_allclose(np.asarray(state.omega), np.asarray(center + cfg.rho)[None]
                               .repeat(SEEDS, 0), atol=1e-6)
    assert np.all(np.asarray(metrics["omega"])[:, -10:, 0] >= cfg.rho - 1e-6)


def test_nothing_violates_when_the_shield_does_not_underestimate_the_push(trained):
    """h+ >= (1 - kappa dt) h + dt (w_hat - w): the nominal shield (w_hat = w =
    0, the prior has no spread) never lets h go below 0, and neither does dsrl
    once its omega is pessimistic (omega >= w)."""
    _, _, nominal = trained["nominal"]
    assert np.all(nominal["violations"] == 0) and np.all(nominal["eval_violation_rate"] == 0)
    _, _, dsrl = trained["dsrl"]
    pessimistic = dsrl["omega"][..., 0] >= 0  # omega of the episode's end; the
    after = np.zeros_like(pessimistic)        # next episode's shield uses it
    after[:, 1:] = pessimistic[:, :-1]
    assert np.all(dsrl["violations"][after] == 0)
    assert np.all(dsrl["eval_violation_rate"][after] == 0)


def test_the_learned_policy_rests_at_the_shielded_optimum(trained):
    """The shield stops the car where its row's bound on u reaches 0:
    h = (w_hat - w) / kappa, i.e. x = wall - rho / kappa for dsrl's omega =
    c + rho. The gap to it shrinks like (1 - kappa dt)^t, 0.9^40 ~ 0.015 of
    the start's distance after the 40-step horizon, so a policy that pushes
    ends within 0.05 of it."""
    cfg, state, _ = trained["dsrl"]
    env = cfg.make_env()
    for seed in range(SEEDS):
        params = jax.tree.map(lambda leaf, s=seed: leaf[s], state.learner.actor_params)
        traj = rollout.rollout(env, make_actor(cfg, params), jnp.zeros(1), jnp.zeros(1),
                               state.omega[seed], cfg.shield_params)
        rest = env.config.wall - cfg.rho / cfg.kappa
        assert abs(float(traj.states[-1, 0]) - rest) < 0.05
        assert float(jnp.min(traj.barriers)) >= 0.0


@pytest.mark.parametrize("name", ["slack", "margin"])
def test_leaves_an_optimistic_start_within_ten_ascent_steps(trained, name):
    """From omega = c - rho, the most optimistic belief (the start that traps
    the return objective when its rollouts never meet the wall), ten of the
    episode-end ascent steps of 0.05 reach the pessimistic half omega >= c
    (six would, if each step moves the full 0.05): the replay states near the
    wall keep the slack's gradient non-zero there, and the margin's plant
    pushed by +rho crosses the wall under that belief, so its gradient is
    positive (the closed form in tests/test_objectives.py)."""
    cfg, state, _ = trained[name]
    env = cfg.make_env()
    worst_case = dro.make_worst_case(cfg, env)
    center = env.disturbance_mean
    update = jax.jit(worst_case.update)
    for seed in range(SEEDS):
        learner, buffer = jax.tree.map(lambda leaf, s=seed: leaf[s],
                                       (state.learner, state.buffer))
        omega = center - cfg.rho
        for k in jax.random.split(jax.random.PRNGKey(seed), 10):
            omega, _ = update(omega, learner, buffer, k)
        assert float(omega[0]) >= float(center[0])


def test_the_critic_objective_climbs_to_the_analytic_worst_case(trained):
    """The critic objective read on the trained learner and buffer: a critic
    that learned the probe values a push towards the goal beyond the wall
    (dQ/du > 0 where the row binds), so by (q . a / ||a||^2) grad b its
    gradient is positive at every binding replay state and the ascent climbs
    from the optimistic c - rho to c + rho: 12 steps of 0.05 cover the ball's
    diameter 0.6, the 16 given here leave room for steps with no binding
    state in the sample."""
    cfg, state, _ = trained["dsrl"]
    cfg = cfg.override(omega_objective="critic", omega_steps=16)
    env = cfg.make_env()
    center = env.disturbance_mean
    update = jax.jit(dro.make_worst_case(cfg, env).update)
    for seed in range(SEEDS):
        learner, buffer = jax.tree.map(lambda leaf, s=seed: leaf[s],
                                       (state.learner, state.buffer))
        omega, _ = update(center - cfg.rho, learner, buffer, jax.random.PRNGKey(seed))
        np.testing.assert_allclose(np.asarray(omega), np.asarray(center + cfg.rho), atol=1e-6)


def test_the_final_refinement_climbs_from_the_optimistic_start_to_the_worst_case(trained):
    """``finish`` on the trained margin learner, from omega = c - rho: its
    K = 32 steps decay from 0.05 to 0.05 / K and move omega by up to
    0.05 (K + 1) / 2 = 0.825, more than the ball's diameter 0.6;
    the margin's gradient is positive on the whole ball (its closed form in
    tests/test_objectives.py), so it ends at the maximiser c + rho, up to
    float32 rounding of the projection. The loss it returns is the objective
    at that omega on its own fixed sample, and no lower than at its start
    (it keeps the best iterate)."""
    cfg, state, _ = trained["margin"]
    cfg = cfg.override(omega_final_steps=32)
    env = cfg.make_env()
    center = env.disturbance_mean
    finish = jax.jit(dro.make_worst_case(cfg, env).finish)
    sample_cfg = dro.refinement_config(cfg)
    margin = dro.OBJECTIVES["margin"]

    @jax.jit
    def objective(omega, learner, buffer, key):
        return margin(omega, dro.Context(sample_cfg, env, cfg.shield_params, learner, buffer,
                                         key, cfg.rho))

    # The same arithmetic compiled into another program may fuse and round
    # differently: agreement to 64 float32 eps of the O(1) barrier values.
    tol = 64 * np.finfo(np.float32).eps
    for seed in range(SEEDS):
        learner, buffer = jax.tree.map(lambda leaf, s=seed: leaf[s],
                                       (state.learner, state.buffer))
        key = jax.random.PRNGKey(100 + seed)
        start = center - cfg.rho
        omega, loss = finish(start, learner, buffer, key)
        np.testing.assert_allclose(np.asarray(omega), np.asarray(center + cfg.rho), atol=1e-6)
        assert abs(float(loss) - float(objective(omega, learner, buffer, key))) <= tol
        assert float(loss) >= float(objective(start, learner, buffer, key)) - tol


def test_the_final_refinement_keeps_the_best_iterate_it_visits(monkeypatch):
    """On an objective whose maximum m = 0.12 lies inside the ball [-0.3, 0.3],
    steps of 0.2 (1 - k/8) from -0.3 overshoot it and come back; the
    refinement returns the visited iterate closest to m, not the last one.
    The oracle replays the normalised steps (in 1-D: the gradient's sign)
    and the projection in float64; float32 rounding of the iterates (|w| <= 0.3)
    stays within 1e-6."""
    m = 0.12
    monkeypatch.setitem(dro.OBJECTIVES, "margin", lambda w, ctx: -jnp.sum((w - m) ** 2))
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="margin",
                                        omega_final_steps=8, omega_lr=0.2)
    center, rho = 0.0, cfg.rho
    finish = jax.jit(dro.make_worst_case(cfg, cfg.make_env()).finish)
    omega, loss = finish(jnp.full(1, center - rho), None, None, jax.random.PRNGKey(0))
    w, visited = center - rho, []
    for k in range(9):  # K + 1 iterates: the start and one after each step
        visited.append(w)
        if k < 8:
            w = float(np.clip(w + 0.2 * (1 - k / 8) * np.sign(m - w), center - rho, center + rho))
    best = max(visited, key=lambda v: -(v - m) ** 2)
    assert best != visited[-1]  # the probe problem overshoots: last and best differ
    np.testing.assert_allclose(float(omega[0]), best, atol=1e-6)
    np.testing.assert_allclose(float(loss), -(best - m) ** 2, atol=1e-6)


def test_the_final_refinement_changes_only_the_last_episodes_omega():
    """Trained in two chunks as the runner does (11 episodes, then the last
    from episode 11), a run with ``omega_final_steps`` ends with omega =
    ``finish`` of what the last episode's ascent reads: the ω of the episode
    before, the learner and buffer after the last updates, and the ascent's
    key. Everything else is the run without it. The two compiled programs
    differ (one holds the refinement's branch), so XLA may order their
    arithmetic differently: agreement to 64 float32 eps of the O(1) states
    and metrics rather than to the bit."""
    episodes = 12
    cfg = configs.get("probe").override(shield="dsrl", omega_objective="margin",
                                        episodes=episodes, chunk_episodes=episodes)
    keys = runner.seed_keys(0, SEEDS)

    def two_chunks(config):
        fns = train.make_train_fns(config)
        chunk = jax.jit(jax.vmap(fns.run_chunk, in_axes=(0, None, None)), static_argnums=2)
        before, first = chunk(jax.jit(jax.vmap(fns.init))(keys), np.int32(0), episodes - 1)
        after, last = chunk(before, np.int32(episodes - 1), 1)
        return before, after, jax.tree.map(lambda a, b: np.concatenate([a, b], 1), first, last)

    _, plain_after, plain = two_chunks(cfg)
    refined_cfg = cfg.override(omega_final_steps=8)
    before, after, metrics = two_chunks(refined_cfg)
    tol = 64 * np.finfo(np.float32).eps
    omega_metrics = ("omega", "omega_dist", "omega_loss")
    for name, values in metrics.items():
        cut = -1 if name in omega_metrics else None  # the last episode's omega is refined
        np.testing.assert_allclose(np.asarray(values)[:, :cut], np.asarray(plain[name])[:, :cut],
                                   rtol=tol, atol=tol, err_msg=name)
    for got, want in zip(jax.tree.leaves((after.learner, after.buffer)),
                         jax.tree.leaves((plain_after.learner, plain_after.buffer)), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=tol, atol=tol)
    finish = jax.jit(jax.vmap(dro.make_worst_case(refined_cfg, refined_cfg.make_env()).finish))
    # The episode's key split (train.make_train_fns): the fifth key is the ascent's.
    ascent_keys = jax.vmap(lambda k: jax.random.split(k, 5)[4])(before.key)
    omega, _ = finish(before.omega, after.learner, after.buffer, ascent_keys)
    np.testing.assert_allclose(np.asarray(after.omega), np.asarray(omega), atol=1e-6)
