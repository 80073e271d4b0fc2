"""Does the robust shield leave the goal reachable? A hand-made controller behind it.

A learned policy that fails behind a shield may fail because of the shield
(its rows forbid every path to the goal) or because of the policy. This takes
the learner out: a hand-made controller (``CONTROLLERS``: on dubins2 a PD law
on the goal error plus a swirl around the obstacle, so that the symmetric
start does not stall on the disc, with the heading held at 0 so that body and
world axes agree; on quad2 a PD law on the goal error with gravity
compensated), with or without a feed-forward of the shift (the command an
integral term converges to; a state-feedback law has none, and under a
constant force f settles about |f| / K_p from the goal). It runs behind the
nominal and the robust shield for several CBF gains kappa = (k, k), on the
evaluation's 32 episodes, without a shift and under the worst of 16 force
directions of size rho (the evaluation's adversarial protocol, chosen for the
law without feed-forward).

Run: .venv/bin/python -m experiments.diagnose_robust_reach --env dubins2   (or quad2)
Writes results/diagnose_robust_reach_<env>.json and its committed copy in docs/results/.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import configs, rollout
from dsrl_jax import evaluate as ev
from dsrl_jax.experiment.machine import describe
from dsrl_jax.policy import LoadedPolicy
from experiments.common import write_result

EPISODES = 32
KAPPAS = (1.0, 2.0, 3.0)
MODES = ("nominal", "robust")


def dubins2_controller(config, feed_forward):
    """PD on the goal error and the velocity, and a swirl that fades with the
    distance from the disc's surface; the force components of ``feed_forward``
    (a disturbance vector, (n,)) are subtracted from the commanded world
    acceleration."""
    gains = CONTROLLERS["dubins2"][1]
    cfg = config.env_config
    goal = jnp.asarray(cfg.goal)
    centre, radius = jnp.asarray(cfg.obstacles[0][:2]), cfg.obstacles[0][2]

    def actor(obs):
        offset, sin, cos, v, turn = obs[:2], obs[2], obs[3], obs[4:6], obs[6]
        r = offset + goal - centre
        dist = jnp.linalg.norm(r)
        tangent = jnp.array([-r[1], r[0]]) / dist
        a = (-gains["kp"] * offset - gains["kd"] * v - feed_forward[3:5]
             + gains["swirl"] * tangent * jnp.exp(-(dist - radius)))
        body = jnp.array([cos * a[0] + sin * a[1], -sin * a[0] + cos * a[1]])
        return jnp.clip(jnp.concatenate([body, (-2.0 * turn - 2.0 * jnp.arctan2(sin, cos))[None]]),
                        -1.0, 1.0)

    return actor


def quad2_controller(config, feed_forward):
    """PD on the goal error and the velocity plus gravity, the force
    components of ``feed_forward`` ((n,)) subtracted, clipped to the thrust box."""
    gains = CONTROLLERS["quad2"][1]
    cfg = config.env_config
    low, high = jnp.asarray(cfg.action_low), jnp.asarray(cfg.action_high)
    hover = jnp.array([0.0, 0.0, cfg.gravity])

    def actor(obs):
        offset, v = obs[:3], obs[3:6]
        a = -gains["kp"] * offset - gains["kd"] * v - feed_forward[3:6]
        return jnp.clip(a + hover, low, high)

    return actor


# Per env: the law, its gains and a description for the table. Each reaches
# the goal behind the nominal shield without a shift (the tables' first rows).
CONTROLLERS = {
    "dubins2": (dubins2_controller, {"kp": 2.0, "kd": 2.0, "swirl": 0.6},
                "a PD law on the goal error with a swirl around the disc, heading held at 0"),
    "quad2": (quad2_controller, {"kp": 1.0, "kd": 2.0},
              "a PD law on the goal error with gravity compensated"),
}


def law_policy(config, env_name):
    """The hand-made law as a one-seed ``LoadedPolicy`` whose parameter is the
    feed-forward, so evaluation's compiled episodes take it as data; the
    shield's rows keep the prior mean."""
    make = CONTROLLERS[env_name][0]
    env = config.make_env()
    return LoadedPolicy(config, {"feed_forward": jnp.zeros((1, env.state_size))},
                        env.disturbance_mean[None],
                        actor_factory=lambda p: make(config, p["feed_forward"]))


def _reach_metrics(env, policy_fn, omega_hat, params, x0, w):
    """One episode's lowest h, success, closest approach to the goal and share
    of infeasible steps (an ``evaluate._episode_fn`` metrics function)."""
    traj = rollout.rollout(env, policy_fn, x0, w, omega_hat, params)
    return {"min_h": jnp.min(traj.barriers), "success": rollout.reached_goal(env, traj.states),
            "closest": jnp.min(jax.vmap(env.goal_distance)(traj.states)),
            "infeasible": jnp.mean(traj.infeasible)}


def episodes(policy, feed_forward, shift):
    """Violation, success, lowest h, the closest approach to the goal and the
    share of steps whose QP was infeasible over the evaluation's episodes,
    under the constant ``shift``."""
    keys = jax.random.split(ev.eval_key(), EPISODES)  # the evaluation's episodes
    fn = ev._episode_fn(policy, _reach_metrics)
    m = jax.device_get(fn({"feed_forward": feed_forward}, policy.omega[0],
                          jnp.tile(shift, (EPISODES, 1)), keys))
    return {"violation_rate": float(np.mean(m["min_h"] < 0)),
            "success_rate": float(np.mean(m["success"])), "min_h": float(np.min(m["min_h"])),
            "closest_goal_distance_median": float(np.median(m["closest"])),
            "infeasible_step_rate": float(np.mean(m["infeasible"]))}


def diagnose(env_name: str) -> dict:
    _, gains, description = CONTROLLERS[env_name]
    base = configs.get(env_name)
    out = {"env": env_name, "episodes": EPISODES, "controller": description,
           "gains": gains, "rho": base.rho, "goal_tolerance": base.env_config.goal_tolerance,
           "machine": describe(), "rows": []}
    if hasattr(base.env_config, "cone_nappes"):  # the quadcopters' barrier: 1 closed, 2 double
        out["cone_nappes"] = base.env_config.cone_nappes
    for kappa in KAPPAS:
        for mode in MODES:
            config = base.override(shield=mode, **{"env.kappa": (kappa, kappa)})
            policy = law_policy(config, env_name)
            none = jnp.zeros(policy.env.state_size)
            worst = ev.evaluate(policy, "adversarial", episodes=EPISODES)
            direction = np.asarray(worst["per_seed"][0]["direction"])
            shift = jnp.asarray(worst["size"] * direction, jnp.float32)
            row = {"kappa": kappa, "mode": mode, "direction": direction.tolist(),
                   "no_shift": episodes(policy, none, none),
                   "worst_shift": episodes(policy, none, shift),
                   "worst_shift_feed_forward": episodes(policy, shift, shift)}
            out["rows"].append(row)
            print(f"kappa {kappa} {mode}: " + "; ".join(
                f"{k} {v['violation_rate']:.0%} violations, {v['success_rate']:.0%} success, "
                f"closest {v['closest_goal_distance_median']:.2f} m, "
                f"{v['infeasible_step_rate']:.1%} infeasible"
                for k, v in row.items() if isinstance(v, dict)), flush=True)
    write_result(f"diagnose_robust_reach_{env_name}", out)
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dubins2", choices=sorted(CONTROLLERS))
    diagnose(parser.parse_args().env)
