"""float32 accuracy of dsrl_jax.qp.solve against its own float64 answer.

Run: .venv/bin/python -m benchmarks.qp_float32_accuracy [--explain]
Prints, per (k, m) group of 4,000 random instances (the generator of
tests/test_qp.py, rounded to float32 first so both precisions see the same
data), the worst |u32 - u64| on feasible and infeasible instances and, for
infeasible ones, the excess norm of the row violations of u32 relative to
u64's (floored at 1e-6, about 8 float32 eps of the data).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_qp import make_instances  # noqa: E402

from dsrl_jax import qp  # noqa: E402

GROUPS = [(2, 2), (2, 3), (2, 6), (3, 2), (3, 3), (3, 6)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--explain", action="store_true",
                   help="after each group, the instances whose excess ratio is above 1e-2: "
                        "their count, largest float64 violation and largest absolute excess")
    args = p.parse_args(argv)
    solve = jax.jit(jax.vmap(qp.solve))
    print("| k | m | data | feasible: max err | n > 1e-5 | infeasible | max err | "
          "share err <= 1e-4 | excess violation max | p99 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for k, m in GROUPS:
        for degenerate in (False, True):
            rng = np.random.default_rng(100 * k + m)
            data = [x.astype(np.float32) for x in make_instances(rng, 4000, k, m, degenerate)]
            d64 = [x.astype(np.float64) for x in data]
            with jax.enable_x64(True):
                u64, info = solve(*d64)
                u64, feas = np.asarray(u64), np.asarray(info.feasible)
            u32 = np.asarray(solve(*data)[0]).astype(np.float64)
            err = np.abs(u32 - u64).max(axis=1)
            A, b = d64[1], d64[2]
            viol = [np.linalg.norm(np.maximum(0, -(np.einsum("nkm,nm->nk", A, u) + b)), axis=1)
                    for u in (u32, u64)]
            inf = ~feas
            excess = (viol[0] - viol[1])[inf] / (viol[1][inf] + 1e-6)
            kind = "degenerate" if degenerate else "generic"
            print(f"| {k} | {m} | {kind} | {err[feas].max():.1e} | {(err[feas] > 1e-5).sum()} "
                  f"of {feas.sum()} | {inf.sum()} | {err[inf].max():.1e} | "
                  f"{np.mean(err[inf] <= 1e-4):.1%} | {excess.max():.1e} | "
                  f"{np.quantile(excess, 0.99):.1e} |", flush=True)
            big = excess > 1e-2
            if args.explain and big.any():
                absolute = (viol[0] - viol[1])[inf][big]
                print(f"  excess > 1e-2: {big.sum()} of {inf.sum()}; float64 violation "
                      f"<= {viol[1][inf][big].max():.1e}, absolute excess "
                      f"<= {absolute.max():.1e}", flush=True)


if __name__ == "__main__":
    main()
