PY ?= .venv/bin/python
ENV ?= dubins1
SEEDS ?= 3

.PHONY: install test test-fast lint bench bench-qp

install:
	python3 -m venv .venv
	.venv/bin/pip install --upgrade pip
	.venv/bin/pip install -e ".[dev]"

test:
	$(PY) -m pytest -q

test-fast:
	$(PY) -m pytest -q -m "not slow"

lint:
	.venv/bin/ruff check dsrl_jax tests experiments benchmarks

bench: bench-qp

bench-qp:
	$(PY) -m benchmarks.bench_qp --out docs/benchmarks.md
