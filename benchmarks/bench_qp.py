"""Throughput of dsrl_jax.qp.solve (and solve+VJP) against jaxopt BoxOSQP.

Run: .venv/bin/python -m benchmarks.bench_qp --out docs/benchmarks.md
Writes (or replaces) the section between the bench-qp markers of --out.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.report import table, write_section
from dsrl_jax import qp
from dsrl_jax.experiment.machine import describe

START, END = "<!-- bench-qp:start -->", "<!-- bench-qp:end -->"
M = 3
OURS_SECONDS = 1.0  # timed calls of ours per row, at least


def _problems(n, k, seed=0):
    rng = np.random.default_rng(seed)
    f = np.float32
    return (rng.normal(size=(n, M)).astype(f) * 2, rng.normal(size=(n, k, M)).astype(f),
            rng.normal(size=(n, k)).astype(f), -np.ones((n, M), f), np.ones((n, M), f))


def _ours(grad):
    def one(u, A, b, lo, hi):
        return qp.solve(u, A, b, lo, hi)[0]

    if not grad:
        return jax.jit(jax.vmap(one))
    loss = lambda *a: jnp.sum(jax.vmap(one)(*a) ** 2)  # noqa: E731
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))


def _boxosqp(grad):
    from jaxopt import BoxOSQP

    solver = BoxOSQP(tol=1e-5, maxiter=4000, implicit_diff=True)

    def one(u, A, b, lo, hi):
        # min 1/2|x|^2 - u.x  s.t.  [A; I] x in [[-b; lo], [inf; hi]]
        C = jnp.concatenate([A, jnp.eye(M, dtype=u.dtype)])
        l = jnp.concatenate([-b, lo])
        h = jnp.concatenate([jnp.full_like(b, jnp.inf), hi])
        sol = solver.run(params_obj=(jnp.eye(M, dtype=u.dtype), -u), params_eq=C,
                         params_ineq=(l, h)).params
        return sol.primal[0]

    if not grad:
        return jax.jit(jax.vmap(one))
    loss = lambda *a: jnp.sum(jax.vmap(one)(*a) ** 2)  # noqa: E731
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))


def _time(fn, args, reps, min_seconds=0.0):
    """(median steady-state call, compile): at least `reps` timed calls, and
    more until they add up to `min_seconds` (calls of a few ms vary by tens of
    percent from one to the next on a shared CPU, so a few do not settle the
    median)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    while len(runs) < reps or sum(runs) < min_seconds:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    steady = statistics.median(runs)
    return steady, first - steady


def _feasible_problems(n, k):
    """n instances of `_problems` that the solver reports feasible."""
    args = _problems(8 * n, k, seed=1)
    feasible = np.asarray(jax.jit(jax.vmap(qp.solve))(*args)[1].feasible)
    return tuple(a[feasible][:n] for a in args)


def run(reps=7, ks=(1, 2, 3, 4)):
    rows = []
    for k in ks:
        for batch in (1, 4096):
            args = _problems(batch, k)
            infeasible = 1 - float(np.mean(jax.jit(jax.vmap(qp.solve))(*args)[1].feasible))
            feasible_args = _feasible_problems(batch, k)
            for grad in (False, True):
                ours, c_ours = _time(_ours(grad), args, reps, OURS_SECONDS)
                ours_f, _ = _time(_ours(grad), feasible_args, reps, OURS_SECONDS)
                osqp_reps = max(2, reps // 3) if batch > 1 else reps
                theirs, c_theirs = _time(_boxosqp(grad), args, osqp_reps)
                rows.append((k, batch, "solve+VJP" if grad else "solve", infeasible,
                             batch / ours, batch / ours_f, batch / theirs, theirs / ours,
                             c_ours, c_theirs))
                print(rows[-1], flush=True)
    return rows


def _markdown(rows, command):
    lines = ["## QP layer (`dsrl_jax.qp`) vs jaxopt BoxOSQP", "",
             f"Machine: {describe()}. float32, m = {M}, jit(vmap), median of repeated "
             f"timed calls after block_until_ready (ours: at least {OURS_SECONDS:g} s of "
             "them). BoxOSQP: tol 1e-5, implicit diff. "
             "Compile = first call minus steady-state call.", "",
             "Data: u_ref ~ N(0, 4), rows and offsets ~ N(0, 1), box [-1, 1]^3; the "
             "\"infeasible\" column is the share of those instances whose box misses the "
             "rows (the least-violation tiers answer them). \"ours, feasible\" times "
             "instances of the same law that are feasible, as a shield's usually are. "
             "k >= 2 is solved in tiers (docs/qp.md): no active row or the most violated "
             "one alone in closed form, then the enumeration of multi-row active sets, "
             "then the infeasible ones, then another row alone, each tier only on the "
             "instances that need it.", "",
             f"Command: `{command}`", ""]
    head = ["k", "batch", "op", "infeasible", "ours solves/s", "ours, feasible",
            "BoxOSQP solves/s", "speedup", "ours compile s", "BoxOSQP compile s"]
    cells = [[str(k), str(n), op, f"{inf:.0%}", f"{a:,.0f}", f"{af:,.0f}", f"{b:,.0f}",
              f"{sp:,.0f}x", f"{ca:.2f}", f"{cb:.2f}"]
             for k, n, op, inf, a, af, b, sp, ca, cb in rows]
    return "\n".join(lines + table(head, cells, numeric_from=None))


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="docs/benchmarks.md")
    p.add_argument("--reps", type=int, default=7)
    p.add_argument("--ks", default="1,2,3,4", help="row counts, comma-separated")
    a = p.parse_args()
    rows = run(a.reps, tuple(int(k) for k in a.ks.split(",")))
    py = os.path.relpath(sys.executable) if ".venv" in sys.executable else "python"
    command = " ".join([py, "-m", "benchmarks.bench_qp", *sys.argv[1:]])
    write_section(a.out, _markdown(rows, command), START, END)


if __name__ == "__main__":
    main()
