"""Run a costly per-instance function only on the instances of a batch that need it (private).

`when_any(fn, flag, *args)` means, for one instance, ``fn(*args) if flag else
zeros``. Under `jax.vmap` a `lax.cond` with a batched predicate becomes a
select that runs both branches for every instance; here the batching rule
instead gathers the flagged instances into chunks and runs `fn` (vmapped)
on those chunks alone, one chunk per pass of a `lax.while_loop`, so the work
is at most #flagged + chunk - 1 instances. A batch with nothing flagged
costs a sum and a cond. Nested `vmap`s (seeds x batch) flatten into one
batch first: the rule calls `when_any` again on the merged axis, so the
outermost level is the one that runs the loop.

The chunk is `CHUNK` instances, or with ``bulk=True`` 1/`BULK` of the batch
(at least `CHUNK`): each pass costs a fixed overhead besides its work, so a
branch that many instances take runs in fewer, larger passes, and a rare
and costly one in small ones. One loop per call keeps `fn` compiled once.

Only for values with no tangent (the solver's forward pass on
`stop_gradient`-ed data): `custom_vmap` has no reverse-mode rule of its own.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

CHUNK = 16
BULK = 8


def _compacted(fn, bulk, flag, args):
    """fn over the rows of `args` where `flag` (n,), zeros elsewhere."""
    n = flag.shape[0]
    chunk = min(n, max(CHUNK, n // BULK) if bulk else CHUNK)
    n_flagged = jnp.sum(flag.astype(jnp.int32))
    out_shape = jax.eval_shape(lambda *a: jax.vmap(fn)(*a), *(a[:chunk] for a in args))
    outs = jax.tree.map(lambda s: jnp.zeros((n,) + s.shape[1:], s.dtype), out_shape)

    def body(carry, order):
        at, outs = carry
        idx = jax.lax.dynamic_slice_in_dim(order, at, chunk)
        valid = at + jnp.arange(chunk) < n_flagged
        sub = [jnp.take(a, idx, axis=0, mode="clip") for a in args]
        res = jax.vmap(fn)(*sub)
        dest = jnp.where(valid, idx, n)
        outs = jax.tree.map(lambda o, r: o.at[dest].set(r, mode="drop"), outs, res)
        return at + chunk, outs

    def run(outs):
        # The flagged instances' indices first, in their order (each goes to
        # its rank among them: a prefix sum and a scatter, not a sort); the
        # rest and the tail pad with index n, which every gather clamps and
        # every scatter drops.
        rank = jnp.cumsum(flag.astype(jnp.int32)) - 1
        order = jnp.full((n + chunk,), n, jnp.int32).at[jnp.where(flag, rank, n + chunk)].set(
            jnp.arange(n, dtype=jnp.int32), mode="drop")
        start = jnp.zeros((), order.dtype)
        return jax.lax.while_loop(lambda c: c[0] < n_flagged, lambda c: body(c, order),
                                  (start, outs))[1]

    # Behind a cond: XLA hoists the loop-invariant part of a loop body (fn's
    # constants, their broadcasts) out of the loop, where it would run even
    # when nothing is flagged.
    return jax.lax.cond(n_flagged > 0, run, lambda o: o, outs)


@functools.cache
def _batched(fn, bulk):
    """The custom_vmap function of `fn` on a leading instance axis."""

    @custom_vmap
    def run(flag, *args):
        return _compacted(fn, bulk, flag, args)

    @run.def_vmap
    def _rule(axis_size, in_batched, flag, *args):
        vals = [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
                for x, b in zip((flag,) + args, in_batched, strict=True)]
        lead = vals[0].shape[:2]
        flat = [x.reshape((lead[0] * lead[1],) + x.shape[2:]) for x in vals]
        outs = run(*flat)
        outs = jax.tree.map(lambda o: o.reshape(lead + o.shape[1:]), outs)
        return outs, jax.tree.map(lambda _: True, outs)

    return run


def when_any(fn, flag: jax.Array, *args: jax.Array, bulk: bool = False):
    """``fn(*args)`` where `flag`, zeros of its output where not (one instance).

    `fn` must be a hashable function of arrays (a module-level function), its
    output a pytree of arrays; `flag` a () bool; `bulk` (static) picks the
    chunk (module docstring).
    """
    outs = _batched(fn, bulk)(flag[None], *(a[None] for a in args))
    return jax.tree.map(lambda o: o[0], outs)
