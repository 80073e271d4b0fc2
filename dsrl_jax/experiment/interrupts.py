"""Stopping long runs cleanly: SIGTERM like Ctrl-C, and no orphaned workers.

Ctrl-C in a terminal reaches the whole process group, so every training
process takes the runner's interrupt path (checkpoint kept, resumable). A
SIGTERM (``kill PID``, a job scheduler) reaches one process only: without
these hooks the parent of a ``--jobs 2`` comparison died and its pool workers
trained on as orphans, still writing into the run folders.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time


class Terminated(KeyboardInterrupt):
    """A SIGTERM, raised where Ctrl-C's KeyboardInterrupt would be."""


# The interrupt a handler below raised, kept until it is turned into an exit
# code. The handler runs in the main thread at its next bytecode, wherever
# that is; inside a finaliser (``__del__``, a weakref callback: JAX runs many
# while it traces) Python prints the exception and carries on, so the raise
# alone can be lost. `raise_pending` raises it again at a safe point.
_PENDING: list[KeyboardInterrupt] = []


def _raise_terminated(signum, frame):
    _PENDING[:] = [Terminated(f"signal {signum}")]
    raise _PENDING[0]


def _raise_interrupt(signum, frame):
    _PENDING[:] = [KeyboardInterrupt()]
    raise _PENDING[0]


def interrupt_on_sigterm() -> None:
    """Make SIGTERM raise ``Terminated`` in the main thread (call from main),
    and keep it, and a Ctrl-C under Python's default handler, for
    `raise_pending`."""
    signal.signal(signal.SIGTERM, _raise_terminated)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _raise_interrupt)


def raise_pending() -> None:
    """Raise the interrupt the handlers received, if one has not yet become an
    exit code (`exit_code`): a long loop calls this between its steps, so an
    interrupt swallowed in a finaliser still stops it."""
    if _PENDING:
        raise _PENDING[0]


EXIT_CODES = (130, 143)  # Ctrl-C, SIGTERM: the shells' 128 + signal number


def exit_code(exc: KeyboardInterrupt) -> int:
    """130 for Ctrl-C, 143 for SIGTERM; the interrupt is handled from here on
    (`raise_pending` forgets it)."""
    _PENDING.clear()
    return EXIT_CODES[1] if isinstance(exc, Terminated) else EXIT_CODES[0]


def interrupt_children() -> None:
    """Send SIGINT to this process's live multiprocessing children."""
    for child in multiprocessing.active_children():
        if child.pid is not None:
            try:
                os.kill(child.pid, signal.SIGINT)
            except ProcessLookupError:  # exited since active_children()
                pass


_PARENT: list[int] = []  # set in a pool worker by stop_with_parent
_INTERRUPTED = threading.Event()  # set in a pool worker after its first interrupt


def stop_with_parent(parent_pid: int, poll_s: float = 1.0, grace_s: float = 60.0) -> None:
    """Process-pool initializer: make interrupts reach this worker, and
    interrupt it once its parent is gone.

    A worker started from a background job of a non-interactive shell
    inherits SIGINT as ignored, so the default handler is set again; SIGTERM
    (a process-group kill, the pool's own clean-up) takes the same path.
    ``run_task`` then exits the worker; if it is still alive ``grace_s`` after
    its parent died (blocked in a compiled chunk), it exits hard.
    """
    _PARENT[:] = [parent_pid]
    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupt_on_sigterm()

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(grace_s)
        os._exit(1)

    threading.Thread(target=watch, name="stop-with-parent", daemon=True).start()


def run_task(fn, *args):
    """Call ``fn(*args)`` in a pool worker, taking interrupts cleanly.

    After a worker's first interrupt it runs no further task: the pool has
    already handed it the next queued ones, which ``cancel_futures`` cannot
    withdraw. If its parent is gone, it exits once ``fn``'s own interrupt
    handling has run (nobody is left to report to).
    """
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt("an earlier task in this worker was interrupted")
    try:
        return fn(*args)
    except KeyboardInterrupt:
        _INTERRUPTED.set()
        if _PARENT and os.getppid() != _PARENT[0]:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        raise
