"""Is the learned omega the maximiser of the ascent's loss, and is that maximiser safe?

The paper's ascent maximises the return's loss ``L(omega)`` (paper eq. loss,
``dsrl_jax.train.omega_loss``) by projected gradient steps from a random start,
expecting the loss to be largest where the shield's rows are hardest to meet.
For every seed of ``results/<env>/dsrl`` this scans ``L`` over 64 directions on
the ball's boundary (radius rho, in the ambiguity set's components) for the
seed's final policy, on 32 fixed initial states and prior draws, and reports

- ``L`` at the learned omega, the best candidate and its direction, the angle
  between the two;
- what the loss's rollouts do with each (final goal distance, crossings);
- the adversarial evaluation (docs/method.md, "Evaluation under distribution
  shift"; its 32 episodes, the worst of 16 directions) with the shield's omega
  set to the learned one and to the best candidate: what the method would give
  if the ascent found the global maximiser.

A best candidate far from the learned omega that violates where the learned
one does not means the method's safety rests on the ascent stopping at a
local maximum.

Run: .venv/bin/python -m experiments.diagnose_landscape --env quad
Writes results/diagnose_landscape_<env>.json and a committed copy in docs/results/.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import dro, load_policy, rollout
from dsrl_jax import evaluate as ev
from dsrl_jax.experiment.machine import describe
from experiments.common import env_argument, env_dir, write_result

CANDIDATES = 64
SAMPLES = 32  # initial states and prior draws per loss evaluation
EPISODES = 32  # adversarial evaluation episodes per direction


def _draws(env, key=None):
    """The loss's initial states and prior draws, common to every omega."""
    key = jax.random.PRNGKey(5) if key is None else key
    k_x, k_w = jax.random.split(key)
    return (jax.vmap(env.sample_initial_state)(jax.random.split(k_x, SAMPLES)),
            jax.vmap(env.sample_disturbance)(jax.random.split(k_w, SAMPLES)))


def _policy_fn(policy, seed: int):
    return policy.actor(seed)


def loss_on_the_sphere(policy, seed: int, omegas: jax.Array, key=None) -> np.ndarray:
    """``L(omega)`` (len(omegas),) for the seed's final policy on common draws."""
    env, cfg = policy.env, policy.config
    x0s, w0s = _draws(env, key)
    policy_fn = _policy_fn(policy, seed)

    def loss(omega):
        return dro.return_loss(env, policy_fn, policy.shield_params, cfg.ddpg.gamma, omega,
                                x0s, w0s)

    return np.asarray(jax.jit(jax.vmap(loss))(omegas))


def loss_rollouts(policy, seed: int, omega: jax.Array, key=None) -> dict:
    """What the loss's rollouts do with ``omega`` in the shield (the plant keeps
    the prior draws): the mean final goal distance and the fraction that cross
    h = 0, i.e. how the loss gets large."""
    env = policy.env
    x0s, w0s = _draws(env, key)
    policy_fn = _policy_fn(policy, seed)

    def one(x0, w0):
        traj = rollout.rollout(env, policy_fn, x0, w0, omega, policy.shield_params)
        return env.goal_distance(traj.states[-1]), jnp.min(traj.barriers) < 0

    dist, crossed = jax.device_get(jax.jit(jax.vmap(one))(x0s, w0s))
    return {"final_goal_distance": float(np.mean(dist)), "crossing_rate": float(np.mean(crossed))}


def with_omega(policy, omega: jax.Array):
    """The same policy with every seed's shield set to ``omega`` (seeds, n)."""
    other = copy.copy(policy)  # shares the learners and the compiled rollouts
    other.omega = omega
    return other


def diagnose(env_name: str) -> dict:
    policy = load_policy(env_dir(env_name) / "dsrl")
    env = policy.env
    center = jnp.asarray(env.disturbance_mean, jnp.float32)
    radius = policy.config.rho
    dims = env.config.ambiguity_dims or tuple(range(env.state_size))
    candidates = center + radius * ev.shift_directions(env.state_size, dims, CANDIDATES)
    rows, best_omegas = [], []
    for seed in range(policy.num_seeds):
        learned = policy.omega[seed]
        values = loss_on_the_sphere(policy, seed, jnp.concatenate([learned[None], candidates]))
        i = int(np.argmax(values[1:]))
        best_omegas.append(candidates[i])
        rows.append({
            "seed": seed, "learned_omega": np.asarray(learned).tolist(),
            "learned_loss": float(values[0]), "best_omega": np.asarray(candidates[i]).tolist(),
            "best_loss": float(values[1 + i]),
            "candidates_above_learned": int(np.sum(values[1:] > values[0])),
            "loss_rollouts_with_learned": loss_rollouts(policy, seed, learned),
            "loss_rollouts_with_best": loss_rollouts(policy, seed, candidates[i]),
            "angle_deg": ev.direction_angle(np.asarray(learned - center),
                                            np.asarray(candidates[i] - center))})
    at = {"learned": policy, "best": with_omega(policy, jnp.stack(best_omegas))}
    for name, pol in at.items():
        worst = ev.evaluate(pol, "adversarial", episodes=EPISODES)
        for row, entry in zip(rows, worst["per_seed"], strict=True):
            row[f"adversarial_with_{name}"] = {
                k: entry[k] for k in ("violation_rate", "success_rate", "min_h")}
    for r in rows:
        print(f"seed {r['seed']}: L = {r['learned_loss']:.2f} at the learned omega "
              f"{np.round(r['learned_omega'], 3).tolist()}, {r['best_loss']:.2f} at the best "
              f"of {CANDIDATES} ({np.round(r['best_omega'], 3).tolist()}, "
              f"{r['angle_deg']:.0f} deg away); worst-shift violations "
              f"{r['adversarial_with_learned']['violation_rate']:.0%} with the learned omega, "
              f"{r['adversarial_with_best']['violation_rate']:.0%} with the best; the loss's "
              f"rollouts end {r['loss_rollouts_with_learned']['final_goal_distance']:.2f} / "
              f"{r['loss_rollouts_with_best']['final_goal_distance']:.2f} m from the goal",
              flush=True)
    result = {"env": env_name, "candidates": CANDIDATES, "loss_samples": SAMPLES,
              "episodes": EPISODES, "ball_radius": radius, "rho": env.config.shift_size,
              "machine": describe(), "seeds": rows}
    write_result(f"diagnose_landscape_{env_name}", result)
    return result


if __name__ == "__main__":
    diagnose(env_argument(__doc__, "quad").env)
