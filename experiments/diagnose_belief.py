"""Is there one shield belief that keeps a trained policy safe? A scan of omega.

A ``dsrl`` shield assumes one disturbance omega for every state. For each seed
of a run folder this replays the evaluation's episodes with the seed's actor
behind the plain rows (``nominal``'s, which take omega as given) for every
belief of a grid over the ambiguity ball (its centre, and directions on the
spheres of radius rho and rho / 2 around it, plus the seed's learned omega),
each under the worst of the 16 mean shifts of size rho of the ``adversarial``
protocol (the same directions and episodes) and without a shift.

A belief is safe for a seed when no episode violates under any of the 16
shifts. For the learned and the best belief it also gives the margin
objective's value (``dro.shifted_margin``) on one fixed sample, 8 of the
evaluation's episodes under each of 32 shifts of size rho: whether the
objective ranks the safe belief above the learned one (the ascent stopped
short) or not (the objective itself misleads); and, for 16 draws of the
objective's random sample at the learned omega, the cosine between its gradient
and omega - c, with the soft-min over rollouts and with the default CVaR share
(negative: one ascent step would move omega into the ball).

If a safe belief that also reaches the goal exists, an objective that finds it
could make one omega distributionally safe for that policy; if none exists, no
constant omega can, and the policy's share of the safety (or a state-dependent
belief, ``robust``) is what remains.

Run: .venv/bin/python -m experiments.diagnose_belief --run results/quad-added/dsrl-margin
Writes ``--out`` (default ``results/diagnose_belief_<run folder's name>.json``;
not inside the run folder, which a retraining refuses to replace with files
that are not its own).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import dro, load_policy, rollout
from dsrl_jax import evaluate as ev
from experiments.common import RESULTS, write_json

EPISODES = 32
BELIEF_DIRECTIONS = 48  # per sphere: ~30 degrees apart on a 3-sphere's surface
# The margin objective's aggregations whose gradient directions are compared:
# the soft-min over rollouts (0) and the default CVaR share.
GRADIENT_SHARES = (0.0, 0.25)


def beliefs(env) -> np.ndarray:
    """(B, n) beliefs: the centre, then BELIEF_DIRECTIONS directions at rho and at rho / 2."""
    center = np.asarray(env.disturbance_mean, np.float32)
    dims = env.config.ambiguity_dims or env.config.shift_dims
    dirs = np.asarray(ev.shift_directions(env.state_size, tuple(dims), BELIEF_DIRECTIONS))
    rho = env.config.shift_size
    return np.concatenate([center[None], center + rho * dirs, center + 0.5 * rho * dirs])


def scan_seed(policy, seed: int, candidates: np.ndarray) -> list[dict]:
    """Worst-of-16 violation rate, its min h and the unshifted success per belief."""
    env = policy.env
    rho = env.config.shift_size
    dirs = ev.shift_directions(env.state_size, env.config.shift_dims, 16)
    shifts = jnp.concatenate([jnp.zeros((1, env.state_size)), rho * dirs])
    keys = jax.random.split(ev.eval_key(), EPISODES)
    shifts_all = jnp.repeat(shifts, EPISODES, axis=0)
    keys_all = jnp.tile(keys, (shifts.shape[0], 1))
    fn = ev._episode_fn(policy)
    rows = []
    for omega in candidates:
        m = jax.device_get(fn(policy.seed_params(seed), jnp.asarray(omega), shifts_all, keys_all))
        viol = np.asarray(m["violation"]).reshape(shifts.shape[0], EPISODES).mean(axis=1)
        min_h = np.asarray(m["min_h"]).reshape(shifts.shape[0], EPISODES).min(axis=1)
        succ = np.asarray(m["success"]).reshape(shifts.shape[0], EPISODES).mean(axis=1)
        worst = 1 + int(np.lexsort((min_h[1:], -viol[1:]))[0])
        rows.append({"omega": np.asarray(omega).tolist(),
                     "worst_violation_rate": float(viol[worst]),
                     "worst_min_h": float(min_h[1:].min()),
                     "success_unshifted": float(succ[0]),
                     "success_worst_shift": float(succ[worst]),
                     "success_min_over_shifts": float(succ[1:].min())})
    return rows


def _soft_min_metrics(env, policy_fn, omega_hat, params, x0, w):
    traj = rollout.rollout(env, policy_fn, x0, w, omega_hat, params)
    return {"soft_min": rollout.soft_min(traj.barriers, dro.MARGIN_TEMPERATURE)}


def margin_value(policy, seed: int, omega, episodes: int = 8, directions: int = 32) -> float:
    """``dro.shifted_margin``'s value for ``omega`` on a fixed sample: ``episodes``
    of the evaluation's episodes under each of ``directions`` shifts of size rho."""
    env = policy.env
    dirs = ev.shift_directions(env.state_size, env.config.shift_dims, directions)
    shifts = jnp.repeat(env.config.shift_size * dirs, episodes, axis=0)
    keys = jnp.tile(jax.random.split(ev.eval_key(), episodes), (dirs.shape[0], 1))
    m = ev._episode_fn(policy, _soft_min_metrics)(policy.seed_params(seed), jnp.asarray(omega),
                                                  shifts, keys)
    return float(rollout.soft_min(m["soft_min"], dro.MARGIN_TEMPERATURE))


def _cosine_fn(policy, share: float, count: int):
    """A jitted ``(actor_params, omega, params, key) -> cos(grad M, omega - c)``
    for the policy's shield, built once per policy, share and count."""
    env, make = policy.env, policy.make_actor
    center = jnp.asarray(env.disturbance_mean)
    rho = env.config.shift_size

    def build():
        def cosine(actor_params, omega, params, k):
            k_x, k_d = jax.random.split(k)
            s0 = jax.vmap(env.reset)(jax.random.split(k_x, count))
            shifts = dro.margin_shifts(env, k_d, rho, count)
            grad = jax.grad(lambda w: dro.shifted_margin(
                env, make(actor_params), params, w, s0.pipeline_state, s0.info["disturbance"],
                shifts, share))(omega)
            grad = jnp.where(env.ambiguity_mask, grad, 0.0)
            d = omega - center
            return grad @ d / (jnp.linalg.norm(grad) * jnp.linalg.norm(d))

        return jax.jit(cosine)

    return ev._bound(policy, ("margin_cosine", share, count), build)


def gradient_cosines(policy, seed: int, omega, share: float, samples: int = 16,
                     count: int = 32) -> list[float]:
    """cos(grad M, omega - c) of the margin objective at ``omega`` for ``samples``
    draws of its random sample (starts, prior draws, turned directions) as the
    ascent makes them: negative where one ascent step would move omega into
    the ball. ``share`` as ``omega_shift_share``."""
    cosine = _cosine_fn(policy, share, count)
    params, omega = policy.seed_params(seed), jnp.asarray(omega)
    keys = jax.random.split(jax.random.PRNGKey(0), samples)
    return [float(cosine(params, omega, k)) for k in keys]


def diagnose(run_dir: Path, out: Path | None = None) -> dict:
    loaded = load_policy(run_dir)
    policy = loaded.with_shield("nominal")  # the plain rows, omega passed per call
    grid = beliefs(policy.env)
    seeds = []
    for seed in range(policy.num_seeds):
        learned = np.asarray(loaded.omega[seed], np.float32)
        rows = scan_seed(policy, seed, np.concatenate([learned[None], grid]))
        own, scan = rows[0], rows[1:]
        safe = [r for r in scan if r["worst_violation_rate"] == 0.0]
        best = max(safe or scan, key=lambda r: (-r["worst_violation_rate"],
                                                r["success_unshifted"] + r["success_worst_shift"],
                                                r["worst_min_h"]))
        margins = {"learned": margin_value(policy, seed, learned),
                   "best": margin_value(policy, seed, np.asarray(best["omega"], np.float32))}
        cosines = {str(share): gradient_cosines(policy, seed, learned, share)
                   for share in GRADIENT_SHARES}
        seeds.append({"seed": seed, "learned": own, "safe_beliefs": len(safe),
                    "beliefs": len(scan), "best": best, "margin_objective": margins,
                    "gradient_cosines": cosines, "scan": scan})
        print(f"seed {seed}: learned omega {np.round(learned, 3).tolist()} worst-of-16 "
              f"violations {own['worst_violation_rate']:.0%}, "
              f"success {own['success_unshifted']:.0%}"
              f" / {own['success_worst_shift']:.0%}; safe beliefs {len(safe)} of {len(scan)}; "
              f"best {np.round(best['omega'], 3).tolist()}: {best['worst_violation_rate']:.0%}, "
              f"success {best['success_unshifted']:.0%} / {best['success_min_over_shifts']:.0%} "
              f"(no shift / worst over shifts); margin objective {margins['learned']:.3f} "
              f"at the learned omega, {margins['best']:.3f} at the best; samples whose "
              f"gradient points into the ball: " + ", ".join(
                  f"{sum(c < 0 for c in v)} of {len(v)} (share {k})" for k, v in cosines.items()),
              flush=True)
    result = {"run": str(run_dir), "env": policy.config.env, "episodes": EPISODES,
              "rho": policy.env.config.shift_size, "seeds": seeds}
    out_path = out or RESULTS / f"diagnose_belief_{Path(run_dir).name}.json"
    write_json(Path(out_path), result)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    diagnose(args.run, args.out)
