"""Shield-swap ablation: how much of a mode's safety is its policy's, how much its shield's.

Each trained ``dsrl*`` policy of a comparison is evaluated under its own shield,
under the nominal shield (rows for the prior's mean) and under the robust
shield (rows tightened over the ball around the prior's mean); the nominal
policy under every dsrl shield (each seed's learned omega, seeds paired) and
under the robust shield. All under the same shift and episodes, so a row
differs from another only by the policy or only by the shield.

Run: .venv/bin/python -m experiments.shield_swap --env quad [--shift refined]
Reads the run folders of results/<env>/ (``make compare`` or ``make reproduce``
makes them); writes results/shield_swap_<env>.json and a committed copy in
docs/results/.
"""

from __future__ import annotations

import argparse
import sys

import jax.numpy as jnp

from dsrl_jax import evaluate
from dsrl_jax.experiment import compare
from dsrl_jax.policy import LoadedPolicy, load_policy
from experiments.common import ENVS, env_dir, write_result


def with_shield(policy: LoadedPolicy, mode: str, omega=None) -> LoadedPolicy:
    """``policy``'s actors behind another shield (``LoadedPolicy.with_shield``);
    without ``omega``, the prior's mean for every seed."""
    if omega is None:
        centre = policy.env.disturbance_mean
        omega = jnp.tile(centre[None], (policy.num_seeds, 1))
    return policy.with_shield(mode, omega)


def pairs(runs: dict[str, LoadedPolicy]) -> list[tuple[str, str, LoadedPolicy]]:
    """(policy's mode, shield, policy behind that shield) for every swap measured."""
    out = []
    dsrl = [m for m in runs if m.startswith("dsrl")]
    for mode in dsrl:
        out += [(mode, mode, runs[mode]), (mode, "nominal", with_shield(runs[mode], "nominal")),
                (mode, "robust", with_shield(runs[mode], "robust"))]
    if "nominal" in runs:
        nominal = runs["nominal"]
        out.append(("nominal", "nominal", nominal))
        out += [("nominal", mode, with_shield(nominal, "dsrl", runs[mode].omega))
                for mode in dsrl if runs[mode].num_seeds == nominal.num_seeds]
        out.append(("nominal", "robust", with_shield(nominal, "robust")))
    return out


def swap(env: str, shift: str, episodes: int, log=print) -> dict:
    folder = env_dir(env)
    # The comparison's modes only (not, e.g., the trajectory figure's early dsrl run).
    runs = {d.name: load_policy(d) for d in sorted(folder.iterdir())
            if (d / "policy.msgpack").exists() and d.name in compare.MODES
            and (d.name.startswith("dsrl") or d.name == "nominal")}
    if not any(m.startswith("dsrl") for m in runs):
        raise FileNotFoundError(f"no dsrl run folder in {folder} (run make compare ENV={env})")
    rows = []
    for policy_mode, shield, policy in pairs(runs):
        log(f"[{env}] {policy_mode} policy behind the {shield} shield under {shift}")
        res = evaluate.evaluate(policy, shift, episodes)
        rows.append({"policy": policy_mode, "shield": shield, "pooled": res["pooled"],
                     "across_seeds": res["across_seeds"]})
    return {"env": env, "shift": shift, "episodes_per_seed": episodes, "rows": rows}


def markdown(result: dict) -> str:
    lines = [f"`{result['env']}` under the `{result['shift']}` shift, "
             f"{result['episodes_per_seed']} episodes per seed; mean ± std over seeds.", "",
             "| policy trained with | shield | violation rate | success rate |",
             "|---|---|---|---|"]
    for r in result["rows"]:
        a = r["across_seeds"]
        lines.append(f"| {r['policy']} | {r['shield']} | {a['violation_rate']['mean']:.2f} ± "
                     f"{a['violation_rate']['std']:.2f} | {a['success_rate']['mean']:.2f} ± "
                     f"{a['success_rate']['std']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="quad", choices=ENVS)
    p.add_argument("--shift", default="refined", choices=evaluate.SHIFTS)
    p.add_argument("--episodes", type=int, default=32)
    args = p.parse_args(argv)
    if args.episodes < 1:
        print(f"error: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    try:
        if not env_dir(args.env).is_dir():
            raise FileNotFoundError(f"{env_dir(args.env)} does not exist (run make compare "
                                    f"ENV={args.env})")
        result = swap(args.env, args.shift, args.episodes)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    result["markdown"] = markdown(result)
    path = write_result(f"shield_swap_{args.env}", result)
    print(result["markdown"])
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
