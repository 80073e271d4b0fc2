"""The infeasible tier's conditioned acceptance on the benchmark's data.

Run: .venv/bin/python -m benchmarks.qp_infeasible_tier
For `benchmarks.bench_qp`'s float32 k = 2 and k = 3 data (4,096 instances
each), the instances that the infeasible tier accepts within its rounding
bound, ENUM_EPS eps (1 + cond(A_SF) + cond(A_RF) + |lam|_1)
(`qp._infeasible_rows`), and would not accept within ENUM_EPS eps alone
(which sends them to the active-set method): their count, their |lam|_1, and how
far the tier's answer and the active-set method's are from float64's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_qp import _problems
from dsrl_jax import _qp_enum, _qp_kkt, qp


def _absolute_and_lam(z):
    eps = jnp.finfo(z.x0.dtype).eps
    s_w, res_s = _qp_enum.least_slack(z.A_w, z.b_w / z.sigma, z.lon, z.hin)
    _, lam_n, res = _qp_enum.project(z.x0, z.An, z.bn + s_w * z.inv_w * z.inv_n, z.lon, z.hin)
    return jnp.maximum(res_s, res) <= qp.ENUM_EPS * eps, jnp.sum(jnp.abs(lam_n))


def main():
    print("| k | instances | accepted only within the rounding bound | their abs(lam)_1 | "
          "tier's error vs float64 | active-set method's error |")
    print("|---|---|---|---|---|---|")
    for k in (2, 3):
        u, A, b, lo, hi = _problems(4096, k)
        e_row = jax.vmap(lambda A, b: _qp_kkt.binade(
            jnp.max(jnp.abs(jnp.concatenate([A, b[:, None]], 1)), 1)))(A, b)
        c = 2.0 ** (-e_row)
        A_s, b_s = A * c[..., None], b * c
        z = jax.vmap(qp._scale_rows)(u, A_s, b_s, lo, hi, e_row)
        feasible = np.asarray(jax.jit(jax.vmap(qp.solve))(u, A, b, lo, hi)[1].feasible)
        tier = jax.jit(jax.vmap(qp._infeasible_rows))(lo, hi, *z)
        absolute, lam = (np.asarray(x) for x in jax.jit(jax.vmap(_absolute_and_lam))(z))
        pick = np.flatnonzero(np.asarray(tier[4]) & ~absolute & ~feasible)
        x_tier = np.asarray(tier[0])[pick]
        x_as = np.asarray(jax.jit(jax.vmap(qp._active_set_rows))(
            u, A_s, b_s, lo, hi, e_row)[0])[pick]
        with jax.enable_x64(True):
            data = [np.asarray(x, np.float64) for x in (u, A, b, lo, hi)]
            x64 = np.asarray(jax.jit(jax.vmap(qp.solve))(*data)[0])[pick]

        def span(x):
            return f"{x.min():.1e} – {x.max():.1e}" if x.size else "–"

        print(f"| {k} | {len(u)} | {len(pick)} | {span(lam[pick])} | "
              f"{span(np.abs(x_tier - x64).max(1))} | {span(np.abs(x_as - x64).max(1))} |")


if __name__ == "__main__":
    main()
