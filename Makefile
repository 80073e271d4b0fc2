PY ?= .venv/bin/python
ENV ?= dubins1
SEEDS ?= 3
COMPARE_SEEDS ?= 5
COMPARE_JOBS ?= 2
SHIELD ?= dsrl
EPISODES ?=
OUT ?=
GRID ?=

EPISODES_ARG = $(if $(EPISODES),--episodes $(EPISODES),)
OUT_ARG = $(if $(OUT),--out $(OUT),)
GRID_ARG = $(if $(GRID),--grid $(GRID),)

.PHONY: install test test-slow lint bench bench-qp bench-train bench-grid bench-startup bench-objectives train sweep compare evaluate reproduce

install:
	python3 -m venv .venv
	.venv/bin/pip install --upgrade pip
	.venv/bin/pip install -e ".[dev,bench]"

# The unit tests are compile-bound (hundreds of small programs, each run a few
# times), so they compile at XLA's backend optimisation level 0 and with XLA's
# older CPU loop emitters instead of its MLIR fusion emitters: together about a
# third of the default compile time, the same programs up to floating-point
# rounding, which the tests' tolerances bound by argument. The slow suite and
# the benchmarks compile as users' runs do.
TEST_XLA_FLAGS = --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false

test:
	XLA_FLAGS="$$XLA_FLAGS $(TEST_XLA_FLAGS)" $(PY) -m pytest -q -m "not slow" -n 2 --dist loadscope --no-loadscope-reorder

test-slow:
	$(PY) -m pytest -q -m slow -n 2

lint:
	.venv/bin/ruff check dsrl_jax tests experiments benchmarks

train:
	$(PY) -m dsrl_jax train --env $(ENV) --shield $(SHIELD) --seeds $(SEEDS) $(EPISODES_ARG) $(OUT_ARG)

sweep:
	$(PY) -m dsrl_jax sweep --env $(ENV) --shield $(SHIELD) --seeds $(SEEDS) $(EPISODES_ARG) $(OUT_ARG) $(GRID_ARG)

bench: bench-qp bench-train bench-grid bench-startup bench-objectives

bench-qp:
	$(PY) -m benchmarks.bench_qp --out docs/benchmarks.md

bench-train:
	$(PY) -m benchmarks.bench_train --out docs/benchmarks.md

bench-grid:
	$(PY) -m benchmarks.bench_grid --out docs/benchmarks.md

bench-startup:
	$(PY) -m benchmarks.bench_startup --out docs/benchmarks.md

bench-objectives:
	$(PY) -m benchmarks.bench_objectives --out docs/benchmarks.md

compare:
	$(PY) -m dsrl_jax compare --env $(ENV) --seeds $(COMPARE_SEEDS) --jobs $(COMPARE_JOBS) --out $(if $(OUT),$(OUT),runs/compare-$(ENV)) $(EPISODES_ARG)

evaluate:
	$(PY) -m dsrl_jax evaluate --run $(RUN) --shift all

reproduce:
	$(PY) -m experiments.reproduce $(if $(FORCE),--force,)
