"""Compiled chunks on disk (``chunk_store``): a stored chunk gives the numbers of a
compiled one, its key sees every input of the program, and a bad file is a miss."""

import contextlib

import jax
import pytest

from dsrl_jax.envs.dubins import Dubins1
from dsrl_jax.experiment import chunk_store, runner


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The store on, in a folder of this test's own."""
    folder = tmp_path / "chunks"
    monkeypatch.setattr(chunk_store, "_enabled", True)
    monkeypatch.setattr(chunk_store, "folder", lambda: folder)
    return folder


def _metrics(run_dir):
    return [[row[c] for c in runner.METRIC_COLUMNS if c != "steps_per_s"]
            for row in runner.read_metrics(run_dir)]


def test_a_second_run_loads_the_stored_chunk_and_gives_the_same_numbers(store, tiny,
                                                                         tmp_path):
    cfg = tiny(shield="dsrl", episodes=4)
    first = runner.run(cfg, tmp_path / "first", seeds=2, progress=False, log=lambda *_: None)
    assert first["chunks_loaded"] == 0 and len(list(store.glob("*.bin"))) == 1
    second = runner.run(cfg, tmp_path / "second", seeds=2, progress=False,
                        log=lambda *_: None)
    assert second["chunks_loaded"] == 1
    assert _metrics(tmp_path / "first") == _metrics(tmp_path / "second")
    assert first["return"] == second["return"]


def test_a_corrupt_stored_chunk_is_a_miss_and_is_replaced(store, tiny, tmp_path):
    cfg = tiny(episodes=2)
    runner.run(cfg, tmp_path / "first", seeds=1, progress=False, log=lambda *_: None)
    (path,) = store.glob("*.bin")
    path.write_bytes(b"not an executable")
    assert chunk_store.load(path.stem) is None
    again = runner.run(cfg, tmp_path / "again", seeds=1, progress=False, log=lambda *_: None)
    assert again["chunks_loaded"] == 0 and chunk_store.load(path.stem) is not None
    assert _metrics(tmp_path / "first") == _metrics(tmp_path / "again")


@contextlib.contextmanager
def _flipped(setting: str):
    """A boolean JAX setting inverted for the block, restored after."""
    value = getattr(jax.config, setting)
    jax.config.update(setting, not value)
    try:
        yield
    finally:
        jax.config.update(setting, value)


def test_the_key_changes_with_every_input_of_the_program(tiny, monkeypatch):
    cfg = tiny()
    w = jax.numpy.zeros((2, 3))
    state = {"w": w, "k": jax.numpy.zeros((2,), jax.numpy.uint32)}
    base = chunk_store.key(cfg.to_json(), state, 2)
    assert chunk_store.key(cfg.to_json(), state, 2) == base  # a pure function of its inputs
    others = [
        chunk_store.key(cfg.override(**{"env.kappa": 2.0}).to_json(), state, 2),
        chunk_store.key(cfg.to_json(), {**state, "w": jax.numpy.zeros((3, 3))}, 2),
        chunk_store.key(cfg.to_json(), {**state, "w": w.astype(jax.numpy.float16)}, 2),
        chunk_store.key(cfg.to_json(), {**state, "w": jax.lax.full((2, 3), 0.0)}, 2),  # weak
        chunk_store.key(cfg.to_json(), {"w": w, "j": state["k"]}, 2),
        chunk_store.key(cfg.to_json(), state, 4),
    ]
    with _flipped("jax_threefry_partitionable"):  # another random stream, same shapes
        others.append(chunk_store.key(cfg.to_json(), state, 2))
    assert chunk_store.key(cfg.to_json(), state, 2) == base
    monkeypatch.setattr(chunk_store, "source_digest", lambda: "edited")
    others.append(chunk_store.key(cfg.to_json(), state, 2))
    monkeypatch.setattr(chunk_store, "_version", lambda dist: "0" if dist == "flax" else "x")
    others.append(chunk_store.key(cfg.to_json(), state, 2))
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX")
    others.append(chunk_store.key(cfg.to_json(), state, 2))
    assert len({base, *others}) == len(others) + 1


def test_another_config_is_a_miss_in_the_runner(store, tiny, tmp_path):
    """Two configs, two stored chunks, and neither run loads the other's."""
    first = runner.run(tiny(episodes=2), tmp_path / "a", seeds=1, progress=False,
                       log=lambda *_: None)
    other = runner.run(tiny(episodes=2, **{"env.kappa": 2.0}), tmp_path / "b", seeds=1,
                       progress=False, log=lambda *_: None)
    assert first["chunks_loaded"] == other["chunks_loaded"] == 0
    assert len(list(store.glob("*.bin"))) == 2


def test_the_store_is_off_for_several_devices_or_processes(monkeypatch):
    from dsrl_jax.experiment import processes

    monkeypatch.setattr(chunk_store, "_enabled", True)
    assert jax.config.jax_compilation_cache_dir  # conftest's cache for the test run
    assert chunk_store.folder() is not None
    monkeypatch.setattr(jax, "device_count", lambda: 2)
    assert chunk_store.folder() is None
    monkeypatch.undo()
    monkeypatch.setattr(chunk_store, "_enabled", True)
    monkeypatch.setattr(processes, "count", lambda: 2)
    assert chunk_store.folder() is None


def test_a_chunk_that_cannot_be_stored_is_not_an_error(store):
    assert chunk_store.store("name", object()) is False
    assert not list(store.glob("*"))


def test_only_the_packages_envs_are_stored_and_only_when_enabled(tiny, tmp_path, monkeypatch):
    """An env defined outside the package could change without the key seeing it."""

    class Elsewhere(Dubins1):
        pass

    assert chunk_store.covers(tiny().make_env())
    assert not chunk_store.covers(Elsewhere(tiny().env_config))
    monkeypatch.setattr(chunk_store, "_enabled", False)
    assert chunk_store.folder() is None and chunk_store.load("anything") is None
    assert chunk_store.store("anything", None) is False
