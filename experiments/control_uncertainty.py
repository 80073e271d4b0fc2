"""Thrust gains in the input matrix (quad_gain): one learned omega, cube and linearised rows.

With an additive disturbance the rows' worst case over the ball is a closed
form per state (the ``robust`` shield). When the disturbance scales the
action, the worst case depends on the action too: the robust set is a
second-order cone in u (docs/method.md, "Uncertainty in the input matrix").
On the policies ``compare`` trained for ``quad_gain`` this script measures
each trained shielded policy behind

- its own shield (``nominal``: the prior's gains; ``dsrl*``: the learned
  single-level omega; ``robust``: the cube rows),
- the cube rows (``robust_inner = "cube"``, a proof for every gain in the
  ball), and
- the linearised rows (``robust_inner = "linearised"``, per state the worst
  gains for the policy's proposal),

under the refined adversary and without a shift, and, on unshifted
episodes, how many executed actions are safe for every gain in the ball
(exactly, ``rows.robust.worst_case_values``).

Run: .venv/bin/python -m experiments.control_uncertainty [--episodes 32]
Reads results/quad_gain/ (trained by ``python -m dsrl_jax compare --env
quad_gain --out results/quad_gain`` when missing); writes
results/control_uncertainty_quad_gain.json and its copy in docs/results/ (with the
comparison, docs/results/quad_gain.json) and the figure
docs/figures/fig_control_uncertainty_quad_gain.png.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax import configs, evaluate, rollout, rows
from dsrl_jax.experiment import compare
from dsrl_jax.experiment.plots import targets_figure
from dsrl_jax.policy import LoadedPolicy, load_policy
from dsrl_jax.rows import robust
from experiments import make_table
from experiments.common import (
    COMMITTED,
    JOBS,
    RESULTS,
    SEEDS,
    cached_comparison,
    env_dir,
    write_json,
    write_result,
)

ENV = "quad_gain"
SHIFTS = ("refined", "nominal")
# An executed action counts as failing the worst case over the ball when its
# exact worst-case value is below -ROUNDING eps times the value's scale
# (|a|_1 max|u| + |b| + margin at the centre): the float32 rounding of that
# value and of the QP's answer on its active rows is a few eps of the scale
# (the active-set method accepts 32 eps), so only actions the rows did not
# account for are counted.
ROUNDING = 64
EVAL_EPISODES = 32  # compare's evaluation episodes per seed (its figures are reused)


def shielded_modes() -> tuple[str, ...]:
    return tuple(m for m in compare.MODES if m != "none")


def comparison(seeds: int = SEEDS) -> dict:
    cached = cached_comparison(ENV, seeds)
    if cached is not None:
        return cached
    return compare.compare(configs.get(ENV), env_dir(ENV), seeds=seeds, progress=True,
                           jobs=JOBS)


def behind(policy: LoadedPolicy, inner: str) -> LoadedPolicy:
    """``policy``'s actors behind the robust shield with ``inner`` rows, built
    around the prior's gains (``LoadedPolicy.with_shield``'s default omega for
    robust)."""
    return policy.with_shield("robust", **{"env.robust_inner": inner})


def exact_safety(policy: LoadedPolicy, episodes: int) -> dict:
    """On episodes with the prior-mean gains from starts drawn with the
    evaluation's key, how many executed actions fail the exact worst case
    over the ball."""
    env, params = policy.env, policy.shield_params
    centre, rho, kappa = env.disturbance_mean, env.config.rho, env.config.kappa
    keys = jax.random.split(evaluate.eval_key(), episodes)
    x0s = jax.vmap(env.sample_initial_state)(keys)

    def one(actor_params, omega, x0):
        traj = rollout.rollout(env, policy.make_actor(actor_params), x0, centre, omega, params)
        return jax.vmap(lambda x, u: _value_and_tolerance(env, x, u, centre, kappa, rho))(
            traj.states[:-1], traj.actions)

    # One program for every seed: the seed's actor and omega are its arguments.
    run = jax.jit(jax.vmap(one, in_axes=(None, None, 0)))
    unsafe, steps, episodes_unsafe, worst = 0, 0, 0, np.inf
    for seed in range(policy.num_seeds):
        values, tol = map(np.asarray, run(policy.seed_params(seed), policy.omega[seed], x0s))
        bad = values < -tol
        unsafe += int(bad.sum())
        steps += bad.size
        episodes_unsafe += int(bad.any(axis=1).sum())
        worst = min(worst, float(values.min()))
    return {"unsafe_steps": unsafe, "steps": steps, "unsafe_share": unsafe / steps,
            "episodes_with_unsafe_step": episodes_unsafe,
            "episodes": episodes * policy.num_seeds, "min_worst_case_value": worst}


def _value_and_tolerance(env, x, u, centre, kappa, rho):
    """The least exact worst-case value over the barriers at (x, u), and the
    rounding tolerance of module constant ROUNDING."""
    A, b = rows.unmargined_rows(env, x, centre, kappa)
    margin = rows.margin(env, x, centre, rho, kappa)
    reach = jnp.max(jnp.maximum(jnp.abs(env.action_low), jnp.abs(env.action_high)))
    scale = jnp.max(jnp.sum(jnp.abs(A), axis=1) * reach + jnp.abs(b) + jnp.abs(margin))
    value = jnp.min(robust.worst_case_values(env, x, u, centre, kappa, rho))
    return value, ROUNDING * jnp.finfo(value.dtype).eps * scale


def _plant_metrics(env, policy_fn, omega_hat, params, x0, w):
    """One evaluation episode's violation and how far its plant's gains lie
    from the ball's centre (the prior mean), in the 2- and max-norms."""
    traj = rollout.rollout(env, policy_fn, x0, w, omega_hat, params)
    offset = w - env.disturbance_mean
    return {"violation": jnp.min(traj.barriers) < 0, "norm": jnp.linalg.norm(offset),
            "max_norm": jnp.max(jnp.abs(offset))}


def violations_by_plant(policy: LoadedPolicy, res: dict, episodes: int) -> dict:
    """Replays the refined adversary's episodes (its per-seed shift, the
    evaluation's keys) and sorts the violating ones by where the plant's
    gains lie: the shifted prior's draw can leave the ball (and the cube)
    that the robust rows cover."""
    env = policy.env
    keys = jax.random.split(evaluate.eval_key(), episodes)
    size = env.config.shift_size
    fn = evaluate._episode_fn(policy, _plant_metrics)
    count = {"violating": 0, "inside_ball": 0, "inside_cube": 0}
    for entry in res["per_seed"]:
        direction = jnp.asarray(entry["direction"], jnp.float32)
        shifts = jnp.tile(size * direction[None], (episodes, 1))
        m = jax.device_get(fn(policy.seed_params(entry["seed"]), policy.omega[entry["seed"]],
                              shifts, keys))
        bad = np.asarray(m["violation"])
        count["violating"] += int(bad.sum())
        count["inside_ball"] += int((bad & (m["norm"] <= env.config.rho)).sum())
        count["inside_cube"] += int((bad & (m["max_norm"] <= env.config.rho)).sum())
    return count


def _figures(res: dict) -> dict:
    pooled, across = res["pooled"], res["across_seeds"]
    return {"violation_rate": pooled["violation_rate"],
            "worst_seed_violation_rate": max(s["violation_rate"] for s in res["per_seed"]),
            "success_rate": across["success_rate"]["mean"]}


def measure(episodes: int, log=print) -> dict:
    comp = comparison()
    entries = []
    for mode in shielded_modes():
        trained = load_policy(env_dir(ENV) / mode)
        shields = {"own": trained, "linearised": behind(trained, "linearised")}
        if mode != "robust":  # robust's own shield is the cube rows
            shields["cube"] = behind(trained, "cube")
        for shield, policy in shields.items():
            entry = {"policy": mode, "shield": shield}
            for shift in SHIFTS:
                cached = _cached(comp, mode, shield, shift) if episodes == EVAL_EPISODES else None
                if cached is None:
                    log(f"[{ENV}] {mode} policy behind the {shield} shield under {shift}")
                    cached = evaluate.evaluate(policy, shift, episodes)
                entry[shift] = _figures(cached)
                if shift == "refined":
                    entry["refined"]["violations_by_plant"] = violations_by_plant(
                        policy, cached, episodes)
            log(f"[{ENV}] {mode} policy behind the {shield} shield: exact worst case")
            entry["exact"] = exact_safety(policy, episodes)
            entries.append(entry)
    return {"env": ENV, "episodes_per_seed": episodes, "seeds": SEEDS,
            "rho": configs.get(ENV).rho, "rounding_eps": ROUNDING, "machine": comp.get("machine"),
            "rows": entries}


def _cached(comp: dict, mode: str, shield: str, shift: str) -> dict | None:
    """The comparison's own evaluation of this pair, where it made one: the
    trained mode itself, and the deployed ``<mode>+robust`` rows (cube)."""
    if shield == "own":
        key = mode
    elif shield == "cube":
        key = f"{mode}+{compare.DEPLOY_SHIELD}"
    else:
        return None
    return comp["modes"].get(key, {}).get("eval", {}).get(shift)


def markdown(result: dict) -> str:
    lines = [f"`{result['env']}`, gain ball of radius {result['rho']}, "
             f"{result['seeds']} seeds x {result['episodes_per_seed']} episodes: under the "
             "refined adversary, violations pooled (worst seed), how many violating episodes "
             "had the plant's gains inside the ball, and success; success without a shift; "
             "and over the unshifted steps, the share whose action fails the CBF row (the "
             "step margin included) for some gain in the ball, its exact worst case below "
             "-64 eps of its scale, and the least worst case met.", "",
             "| policy trained with | shield | violations (worst seed) | of them, gains "
             "inside the ball | success | success, no shift | steps failing the row's worst "
             "case | its least value |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        ref, nom, ex = r["refined"], r["nominal"], r["exact"]
        by_plant = ref["violations_by_plant"]
        lines.append(f"| {r['policy']} | {r['shield']} | {ref['violation_rate']:.1%} "
                     f"({ref['worst_seed_violation_rate']:.0%}) | {by_plant['inside_ball']} of "
                     f"{by_plant['violating']} | {ref['success_rate']:.0%} | "
                     f"{nom['success_rate']:.0%} | {ex['unsafe_share']:.1%} | "
                     f"{ex['min_worst_case_value']:.3g} |")
    return "\n".join(lines) + "\n"


SHIELD_TITLES = {"own": "each policy's own shield", "cube": "robust, cube rows",
                 "linearised": "robust, linearised rows"}


def figure_panels(result: dict) -> list[dict]:
    """One panel per shield, a point per trained policy (refined adversary)."""
    panels = []
    for shield, title in SHIELD_TITLES.items():
        points = [{"mode": r["policy"], "success": r["refined"]["success_rate"],
                   "violation": r["refined"]["violation_rate"], "deployed": shield != "own"}
                  for r in result["rows"] if r["shield"] == shield]
        panels.append({"env": f"{result['env']}: {title}", "adversary": "refined",
                       "success_floor": 0.9,
                       "violation_ceiling": make_table.POOLED_MAX_VIOLATION, "points": points})
    return panels


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=EVAL_EPISODES)
    args = p.parse_args(argv)
    if args.episodes < 1:
        print(f"error: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    result = measure(args.episodes)
    result["markdown"] = markdown(result)
    path = write_result(f"control_uncertainty_{ENV}", result)
    panels = figure_panels(result)
    write_json(RESULTS / f"fig_control_uncertainty_{ENV}.json", panels)
    fig = targets_figure(panels, RESULTS / f"fig_control_uncertainty_{ENV}.png",
                         title="Trained policies behind each shield (colour: the shield they "
                               "trained behind); the shaded corner: <= 2% violations, >= 90% "
                               "success")
    # The comparison behind the own and cube rows, committed beside the result.
    shutil.copy2(env_dir(ENV) / "comparison.json", COMMITTED / f"{ENV}.json")
    Path("docs/figures").mkdir(parents=True, exist_ok=True)
    shutil.copy2(fig, Path("docs/figures") / fig.name)  # the copy results.md shows
    print(result["markdown"])
    print(f"wrote {path} and {fig}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
