"""Stopping runs: SIGTERM behaves like Ctrl-C and leaves no orphaned workers."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dsrl_jax.experiment import interrupts

ROOT = Path(__file__).resolve().parents[1]


def test_sigterm_raises_terminated_a_keyboard_interrupt():
    previous = signal.getsignal(signal.SIGTERM)
    try:
        interrupts.interrupt_on_sigterm()
        with pytest.raises(KeyboardInterrupt) as info:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs at the next bytecode
        assert isinstance(info.value, interrupts.Terminated)
    finally:
        signal.signal(signal.SIGTERM, previous)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_sigterm_swallowed_in_a_finaliser_is_raised_again(swallowed_sigterm):
    """The handler's raise is lost (the fixture's ``__del__`` got it), yet the
    signal is kept: `raise_pending` raises it until it becomes an exit code."""
    with pytest.raises(interrupts.Terminated) as info:
        interrupts.raise_pending()
    assert interrupts.exit_code(info.value) == 143
    interrupts.raise_pending()  # handled: nothing left to raise


def test_no_signal_no_pending_interrupt():
    interrupts.raise_pending()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie child of an exited parent is reaped by init; treat it as gone.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pids, timeout=30.0):
    end = time.time() + timeout
    while time.time() < end and any(_alive(p) for p in pids):
        time.sleep(0.2)
    return [p for p in pids if _alive(p)]


# A stand-in for one mode's training, run by compare.train_all's real pool
# with more runs than jobs (the pool queues the extra one in a worker): each
# task records its pid, then "trains" until interrupted, and notes whether the
# interrupt reached it as a KeyboardInterrupt (the runner's checkpoint path).
SCRIPT = textwrap.dedent('''
    import os, sys, time
    from pathlib import Path
    from dsrl_jax.experiment import compare, interrupts

    OUT = Path(sys.argv[1])

    def fake_train(run, progress):
        (OUT / f"worker-{os.getpid()}-{run}").write_text("")
        try:
            time.sleep(120)
        except KeyboardInterrupt:
            (OUT / f"interrupted-{os.getpid()}-{run}").write_text("")
            raise
        (OUT / f"finished-{run}").write_text("")

    if __name__ == "__main__":
        interrupts.interrupt_on_sigterm()
        try:
            compare.train_all([1, 2, 3], jobs=2, log=lambda *a: None, train_fn=fake_train)
        except KeyboardInterrupt as exc:
            sys.exit(interrupts.exit_code(exc))
''')


def _pids(tmp_path, prefix):
    return {int(p.name.split("-")[1]) for p in tmp_path.glob(f"{prefix}-*")}


@pytest.fixture
def fake_compare(tmp_path):
    """Start the script (SIGINT ignored, as in a shell's background job) and
    wait for two running tasks; kill whatever is left at the end."""
    script = tmp_path / "fake_compare.py"
    script.write_text(SCRIPT)
    procs, workers = [], []

    def start():
        proc = subprocess.Popen(
            [sys.executable, str(script), str(tmp_path)], cwd=ROOT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        procs.append(proc)
        end = time.time() + 90
        while time.time() < end and len(_pids(tmp_path, "worker")) < 2:
            time.sleep(0.2)
        workers.extend(_pids(tmp_path, "worker"))
        assert len(workers) == 2, "the pool's workers did not start"
        return proc, list(workers)

    yield start
    for pid in [p.pid for p in procs] + workers:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def _assert_stopped_cleanly(tmp_path, workers):
    assert _wait_gone(workers) == []
    # Each worker went through the KeyboardInterrupt path, not a hard kill, and
    # the third, queued run never started.
    assert _pids(tmp_path, "interrupted") == set(workers)
    assert len(list(tmp_path.glob("worker-*"))) == 2
    assert not list(tmp_path.glob("finished-*"))


def test_sigterm_to_the_parent_stops_its_pool_workers(tmp_path, fake_compare):
    proc, workers = fake_compare()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 143
    _assert_stopped_cleanly(tmp_path, workers)


def test_workers_stop_when_their_parent_is_killed(tmp_path, fake_compare):
    proc, workers = fake_compare()
    proc.kill()  # SIGKILL: no handler runs in the parent
    proc.wait(timeout=30)
    _assert_stopped_cleanly(tmp_path, workers)
