"""Stopping long runs cleanly: SIGTERM like Ctrl-C, and no orphaned workers.

Ctrl-C in a terminal reaches the whole process group, so every training
process takes the runner's interrupt path (checkpoint kept, resumable). A
SIGTERM (``kill PID``, a job scheduler) reaches one process only: without
these hooks the parent of a ``--jobs 2`` comparison died and its pool workers
trained on as orphans, still writing into the run folders.
"""

from __future__ import annotations

import os
import signal
import threading
import time


class Terminated(KeyboardInterrupt):
    """A SIGTERM, raised where Ctrl-C's KeyboardInterrupt would be."""


def _raise_terminated(signum, frame):
    raise Terminated(f"signal {signum}")


def interrupt_on_sigterm() -> None:
    """Make SIGTERM raise ``Terminated`` in the main thread (call from main)."""
    signal.signal(signal.SIGTERM, _raise_terminated)


def interrupt_children() -> None:
    """Send SIGINT to this process's live multiprocessing children."""
    import multiprocessing

    for child in multiprocessing.active_children():
        if child.pid is not None:
            os.kill(child.pid, signal.SIGINT)


_PARENT: list[int] = []  # set in a pool worker by stop_with_parent


def stop_with_parent(parent_pid: int, poll_s: float = 1.0, grace_s: float = 60.0) -> None:
    """Process-pool initializer: interrupt this worker once its parent is gone.

    SIGINT takes the runner's Ctrl-C path inside the task; ``run_task`` then
    exits the worker, and if it is still alive ``grace_s`` later (a task not
    wrapped in ``run_task``, blocked on the dead parent's queue), it exits.
    """
    _PARENT[:] = [parent_pid]

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(grace_s)
        os._exit(1)

    threading.Thread(target=watch, name="stop-with-parent", daemon=True).start()


def run_task(fn, *args):
    """Call ``fn(*args)`` in a pool worker; if an interrupt arrives after the
    parent died, exit once ``fn``'s own interrupt handling has run (there is
    no one left to report to, and the pool would keep the worker waiting)."""
    try:
        return fn(*args)
    except KeyboardInterrupt:
        if _PARENT and os.getppid() != _PARENT[0]:
            os._exit(130)
        raise
