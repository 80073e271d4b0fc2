"""Stopping runs: SIGTERM behaves like Ctrl-C and leaves no orphaned workers."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dsrl_jax import interrupts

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


# A stand-in for one mode's training, run by compare.train_all's real pool:
# it records its pid, then "trains" until interrupted, and notes whether the
# interrupt reached it as a KeyboardInterrupt (the runner's checkpoint path).
SCRIPT = textwrap.dedent('''
    import os, sys, time
    from pathlib import Path
    from dsrl_jax import compare, interrupts

    OUT = Path(sys.argv[1])

    def fake_train(run, progress):
        (OUT / f"worker-{os.getpid()}").write_text("")
        try:
            time.sleep(120)
        except KeyboardInterrupt:
            (OUT / f"interrupted-{os.getpid()}").write_text("")
            raise

    if __name__ == "__main__":
        interrupts.interrupt_on_sigterm()
        try:
            compare.train_all([1, 2], jobs=2, log=lambda *a: None, train_fn=fake_train)
        except interrupts.Terminated:
            sys.exit(130)
''')


def _start(tmp_path):
    script = tmp_path / "fake_compare.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], cwd=ROOT)
    end = time.time() + 60
    while time.time() < end and len(list(tmp_path.glob("worker-*"))) < 2:
        time.sleep(0.2)
    workers = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
    assert len(workers) == 2, "the pool's workers did not start"
    return proc, workers


def test_sigterm_to_the_parent_stops_its_pool_workers(tmp_path):
    proc, workers = _start(tmp_path)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    assert _wait_gone(workers) == []
    # Each worker went through the KeyboardInterrupt path, not a hard kill.
    assert {int(p.name.split("-")[1]) for p in tmp_path.glob("interrupted-*")} == set(workers)


def test_workers_stop_when_their_parent_is_killed(tmp_path):
    proc, workers = _start(tmp_path)
    proc.kill()  # SIGKILL: no handler runs in the parent
    proc.wait(timeout=30)
    assert _wait_gone(workers) == []
    assert {int(p.name.split("-")[1]) for p in tmp_path.glob("interrupted-*")} == set(workers)
