"""One training across two JAX processes (jax.distributed over CPU collectives):
the same per-seed numbers as one process, and clear refusals."""

import csv
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from dsrl_jax.experiment import cli

# The probe's one-dimensional plant compiles quickest; 2 chunks of 2 episodes
# pass a checkpoint and the policy file between chunks through the gathers.
TINY = ["--env", "probe", "--shield", "nominal", "--quiet", "--set", "episodes=4",
        "chunk_episodes=2", "warmup_steps=30", "buffer_capacity=500", "env.horizon=20",
        "ddpg.batch_size=16", "ddpg.actor_hidden=(16,)", "ddpg.critic_hidden=(16,)"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_across_two(out, seeds, follower=None, run_args=None):
    """Both processes' (exit code, stdout, stderr), process 0 first; ``run_args``
    replaces the run arguments of both, ``follower`` those of process 1."""
    port = _free_port()
    run = run_args if run_args is not None and run_args[0] == "--resume" else \
        ["--out", str(out), "--seeds", str(seeds), *(run_args or TINY)]
    procs = [subprocess.Popen(
        [sys.executable, "-m", "dsrl_jax", "train", *(follower if i and follower else run),
         "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
         "--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in (0, 1)]
    return [(p.wait(timeout=600), p.stdout.read(), p.stderr.read()) for p in procs]


def _rows(run_dir):
    """metrics.csv without its wall-clock column."""
    with open(run_dir / "metrics.csv") as fh:
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in csv.DictReader(fh)]


def test_two_processes_train_the_numbers_of_one_process_with_two_devices(tmp_path):
    """Each process computes its own seed, process 0 writes the folder. The
    reference is one process with two host devices: the same program split
    the same way, so every metric agrees to the bit."""
    results = _train_across_two(tmp_path / "two", seeds=2)
    assert [rc for rc, _, _ in results] == [0, 0], results
    assert "process 1: trained its seeds" in results[1][1]
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    subprocess.run([sys.executable, "-m", "dsrl_jax", "train", "--out", str(tmp_path / "one"),
                    "--seeds", "2", *TINY], env=dict(os.environ, XLA_FLAGS=flags.strip()),
                   check=True, capture_output=True)
    two, one = _rows(tmp_path / "two"), _rows(tmp_path / "one")
    assert len(two) == 8 and two == one
    # --resume on both: process 1 gets the config and the checkpoint from process 0.
    # A 2-episode run, its stored config then asking for 4, continues to the 4-episode
    # run's numbers.
    short = [a if a != "episodes=4" else "episodes=2" for a in TINY]
    _train_across_two(tmp_path / "cont", seeds=2, follower=None, run_args=short)
    stored = tmp_path / "cont" / "config.json"
    stored.write_text(stored.read_text().replace('"episodes": 2,', '"episodes": 4,'))
    resumed = _train_across_two(None, seeds=2, run_args=["--resume", str(tmp_path / "cont"),
                                                         "--quiet"])
    assert [rc for rc, _, _ in resumed] == [0, 0], resumed
    assert _rows(tmp_path / "cont") == two
    # Three seeds cannot be split over two devices: both processes refuse, exit 2.
    results = _train_across_two(tmp_path / "three", seeds=3)
    assert [rc for rc, _, _ in results] == [2, 2], results
    assert all("multiple of 2 seeds" in err for _, _, err in results)
    # --resume on one process only would pair a broadcast with a gather: refused.
    results = _train_across_two(tmp_path / "mixed", seeds=2,
                                follower=["--resume", str(tmp_path / "two"), "--quiet"])
    assert [rc for rc, _, _ in results] == [2, 2], results
    assert "process 1 differs from process 0 in resume" in results[1][2]
    assert "another process differs" in results[0][2]


@pytest.mark.parametrize("flags, match", [
    (["--coordinator", "127.0.0.1:1"], "together"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
     "--process-id in [0, 2)"),
    (["--coordinator", "127.0.0.1:1", "--num-processes", "0", "--process-id", "0"],
     "--num-processes must be >= 1"),
])
def test_bad_process_flags_exit_2_with_one_line(flags, match, capsys):
    assert cli.main(["train", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_a_grid_sweep_refuses_processes(capsys):
    argv = ["sweep", "--grid", "rho=0.1,0.2", "--coordinator", "127.0.0.1:1",
            "--num-processes", "2", "--process-id", "0"]
    assert cli.main(argv) == 2
    assert "one process" in capsys.readouterr().err


def test_a_lost_process_stops_the_other_at_its_next_gather(tmp_path):
    """kill -9 of process 1 mid-run: process 0 fails its next gather and
    exits 1 at once with a line saying how to go on, never hanging in
    jax.distributed's shutdown barrier (which waits for a heartbeat timeout)."""
    port, out = _free_port(), tmp_path / "lost"
    long = [a if a != "episodes=4" else "episodes=2000" for a in TINY]
    procs = [subprocess.Popen(
        [sys.executable, "-m", "dsrl_jax", "train", "--out", str(out), "--seeds", "2", *long,
         "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    deadline = time.monotonic() + 300
    while not (out / "metrics.csv").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    procs[1].send_signal(signal.SIGKILL)
    procs[1].wait(timeout=60)
    killed = time.monotonic()
    rc = procs[0].wait(timeout=120)
    err = procs[0].stderr.read().strip().splitlines()
    assert rc == 1, (rc, err[-3:])
    assert "a process of this run stopped" in err[-1] and "--resume" in err[-1]
    # A gather follows every chunk (milliseconds here); the heartbeat timeout is 100 s.
    assert time.monotonic() - killed < 30


def test_a_sigterm_to_process_0_keeps_the_periodic_checkpoint_and_names_every_process(
        tmp_path):
    """SIGTERM to process 0 mid-run (checkpoints after every chunk): it exits
    143 saying to resume on every process; process 1 loses its peer at its next
    gather and exits 1; the folder keeps a checkpoint."""
    port, out = _free_port(), tmp_path / "stopped"
    long = [a if a != "episodes=4" else "episodes=2000" for a in TINY]
    procs = [subprocess.Popen(
        [sys.executable, "-m", "dsrl_jax", "train", "--out", str(out), "--seeds", "2", *long,
         "--checkpoint-every", "0", "--coordinator", f"127.0.0.1:{port}", "--num-processes",
         "2", "--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True) for i in (0, 1)]
    deadline = time.monotonic() + 300
    while not (out / "checkpoint" / "meta.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    procs[0].send_signal(signal.SIGTERM)
    codes = [p.wait(timeout=120) for p in procs]
    last = procs[0].stdout.read().strip().splitlines()[-1]
    assert codes == [143, 1], (codes, last)
    assert f"--resume {out} (on every process, with the same --coordinator flags)" in last
    assert (out / "checkpoint" / "meta.json").exists()
