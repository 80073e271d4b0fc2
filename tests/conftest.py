"""Shared test fixtures. x64 is enabled per test via `jax.experimental.enable_x64`,
never globally, so float32 behaviour is what the library ships."""
import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
