"""Shared test fixtures. x64 is enabled per test via `jax.experimental.enable_x64`,
never globally, so float32 behaviour is what the library ships."""
import os
import shutil
import signal
import tempfile
import time

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# One persistent compilation cache per test run, shared by the xdist workers
# and the subprocesses tests start: the many tiny trainings compile the same
# programs, and a cached executable is the same executable (same numbers).
# Tests of the cache itself point JAX elsewhere.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), "dsrl_jax-test-xla", _RUN))
_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"]  # a test may change the variable

from dsrl_jax import configs  # noqa: E402


def tiny_config(shield="nominal", episodes=4, **kw):
    """A dubins1 config small enough to train in seconds (20-step episodes,
    16-wide networks); overrides by dotted name."""
    cfg = configs.get("dubins1").override(
        shield=shield, episodes=episodes, chunk_episodes=2, warmup_steps=30,
        buffer_capacity=500, **{"env.horizon": 20, "ddpg.batch_size": 16,
                                "ddpg.actor_hidden": (16,), "ddpg.critic_hidden": (16,)})
    return cfg.override(**kw) if kw else cfg


class _KillsItselfWhenCollected:
    """An object whose finaliser sends this process a SIGTERM and waits for
    the handler: Python prints and ignores an exception raised in ``__del__``."""

    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(500):  # the handler runs at one of these bytecodes
            time.sleep(0.01)


@pytest.fixture
def swallowed_sigterm():
    """The CLI's signal handlers installed, and one SIGTERM received inside a
    finaliser, where its exception is lost; the handlers are restored after."""
    from dsrl_jax.experiment import interrupts

    previous = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    interrupts.interrupt_on_sigterm()
    try:
        obj = _KillsItselfWhenCollected()
        del obj  # the only reference: __del__ runs here, and its exception is swallowed
        yield
    finally:
        signal.signal(signal.SIGTERM, previous[0])
        signal.signal(signal.SIGINT, previous[1])
        interrupts._PENDING.clear()


@pytest.fixture(scope="session")
def tiny():
    """``tiny_config`` as a fixture: ``tiny(shield=..., episodes=..., **overrides)``."""
    return tiny_config


# Modules in the order the two workers take them up (the Makefile runs
# loadscope without its reordering by test count): the longest first, so that
# no worker is still in a long module when the other has run out. Unnamed
# modules follow in file order.
LONGEST_FIRST = ("test_training_slow.py", "test_train.py", "test_qp.py", "test_brax.py",
                 "test_probe.py", "test_cbf.py", "test_evaluate.py", "test_run_folders.py",
                 "test_processes.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps file order


def pytest_sessionfinish(session, exitstatus):
    # The run's cache is its own (tens of MB): the process that made it (the
    # xdist controller, or a lone pytest) removes it; a cache the caller named
    # is left alone.
    if _OWN_CACHE and "PYTEST_XDIST_WORKER" not in os.environ:
        shutil.rmtree(_CACHE, ignore_errors=True)
