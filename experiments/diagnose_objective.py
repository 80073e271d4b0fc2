"""Does a learned omega mean what its objective says? First-order conditions.

For each seed of a dsrl run folder this restores the final training state
(learner, replay buffer, omega) and, over ``--states`` replay states under the
final actor, computes the gradient g of the run's own omega objective
(``dro.OBJECTIVES[config.omega_objective]``) at the learned omega. A maximiser
on the ball's boundary has g along omega - c (the first-order condition of
``max J s.t. ||omega - c|| <= rho``); the angle between them says how far the
ascent's end is from one. For the ``slack`` objective the script also forms
the envelope direction -sum_i sum_j lam_ij grad_omega (a_j . u_R + b_j) from the
QP's multipliers at the same states (those the objective averages over),
independently of autodiff through the QP.
Both angles are computed on the ambiguity components only.

Run: .venv/bin/python -m experiments.diagnose_objective --run runs/quad-dsrl-slack
Writes <run>/diagnose_objective.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import dro, train
from dsrl_jax import shield as shield_lib
from dsrl_jax.buffer import buffer_sample
from dsrl_jax.evaluate import direction_angle
from dsrl_jax.experiment import runner
from dsrl_jax.policy import make_actor


def _envelope(config, env, learner, batch, omega):
    """-sum_j lam_j grad_omega (a_j . u_R + b_j), mean over the batch's states
    (with ``omega_cvar < 1``, over the share the shield corrects most, as the
    objective averages)."""
    actor = make_actor(config, learner.actor_params)
    lo, hi = env.action_low, env.action_high

    def one(x, obs):
        u = jnp.clip(actor(obs), lo, hi)
        u_r, info = shield_lib.rectify(u, x, omega, env, config.shield_params)

        def row(w):
            A, b = shield_lib.shield_rows(env, x, w, config.shield_params)
            return A @ jax.lax.stop_gradient(u_r) + b

        return -2.0 * info.multipliers @ jax.jacobian(row)(omega), jnp.sum(jnp.square(u_r - u))

    directions, slacks = jax.vmap(one)(batch.x, batch.obs)
    kept = jax.lax.top_k(slacks, dro.tail_count(slacks.shape[0], config.omega_cvar))[1]
    return jnp.mean(directions[kept], axis=0)


def diagnose(run_dir: Path, states: int) -> dict:
    config = runner.read_config(run_dir).override(omega_states=states)
    if config.shield != "dsrl":
        raise ValueError(f"{run_dir} is a {config.shield} run; the diagnosis needs dsrl")
    seeds = int(json.loads((run_dir / "run.json").read_text())["seeds"])
    fns = train.make_train_fns(config)
    env = fns.env
    template = jax.device_get(jax.vmap(fns.init)(runner.seed_keys(0, seeds)))
    state, meta = runner.load_checkpoint(run_dir, template)
    objective = dro.OBJECTIVES[config.omega_objective]
    mask = np.asarray(env.ambiguity_mask).astype(bool)
    center = np.asarray(env.disturbance_mean)
    rows = []
    for seed in range(seeds):
        learner, buffer, omega = jax.tree.map(lambda leaf, s=seed: leaf[s],
                                              (state.learner, state.buffer, state.omega))
        key = jax.random.PRNGKey(seed)

        def value(w, learner, buffer, key):
            return objective(w, dro.Context(config, env, config.shield_params, learner, buffer,
                                            key, config.rho))

        grad = np.asarray(jax.jit(jax.grad(value))(omega, learner, buffer, key))
        offset = np.asarray(omega) - center
        row = {"seed": seed, "omega": np.asarray(omega).round(4).tolist(),
               "omega_dist": float(np.linalg.norm(offset)), "rho": config.rho,
               "gradient": grad.tolist(),
               "foc_angle_deg": direction_angle(grad[mask], offset[mask])}
        if config.omega_objective == "slack":
            batch = buffer_sample(buffer, key, states)  # the objective's own states
            env_dir = np.asarray(jax.jit(lambda b, w, ln: _envelope(config, env, ln, b, w))(
                batch, omega, learner))
            row["envelope"] = env_dir.tolist()
            row["envelope_angle_deg"] = direction_angle(env_dir[mask], offset[mask])
            row["envelope_vs_gradient_deg"] = direction_angle(env_dir[mask], grad[mask])
        rows.append(row)
    return {"run": str(run_dir), "env": config.env, "objective": config.omega_objective,
            "states": states, "episodes_done": meta["episodes_done"], "seeds": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a dsrl run folder with its checkpoint")
    p.add_argument("--states", type=int, default=4096, help="replay states (default 4096)")
    args = p.parse_args(argv)
    run_dir = Path(args.run)
    try:
        if args.states < 1:
            raise ValueError(f"--states must be >= 1, got {args.states}")
        result = diagnose(run_dir, args.states)
    except (ValueError, runner.RunError, OSError) as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    (run_dir / "diagnose_objective.json").write_text(json.dumps(result, indent=2))
    for row in result["seeds"]:
        extra = (f", envelope {row['envelope_angle_deg']:.1f} deg"
                 if "envelope_angle_deg" in row else "")
        print(f"seed {row['seed']}: |omega - c| {row['omega_dist']:.3f} of {row['rho']:g}, "
              f"gradient vs omega - c {row['foc_angle_deg']:.1f} deg{extra}")
    print(f"wrote {run_dir / 'diagnose_objective.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
