# Two commands do all the set-up on a fresh machine:
#   make train   - creates .venv, installs the project, runs the default training
#   make test    - creates .venv, installs the project with test extras, runs lint and tests
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Compiled XLA programs are cached outside the clone, so repeated runs skip recompiles.
export JAX_COMPILATION_CACHE_DIR ?= $(HOME)/.cache/bippo_jax/jax
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS ?= 1
ARGS ?=
# XLA's older CPU loop emitters instead of its new fusion emitters: CPU code generation only.
# `make train` compiled in 58.7 s instead of 65.3 s and ran at 6.2k instead of 5.3k steps/s;
# a tiny MJX BI-PPO train_fn at the tests' settings compiled in 23 s instead of 46 s
# (benchmarks/results/cpu-compile-flags-2026-12-17.md). A user's own XLA_FLAGS come after
# and win. XLA aborts on a flag it does not know: the jaxlib that constraints.txt pins (0.10.2)
# has it, jaxlib 0.11.2 does not (checked on an H100 machine, 2026-12-17).
export XLA_FLAGS := --xla_cpu_use_fusion_emitters=false $(XLA_FLAGS)
# The suite is bound by single-threaded XLA compiles: two worker processes keep both of a
# 2-core machine's cores busy (924 s -> 685 s cold). Each test file stays in one worker, so
# its module fixtures (one compiled program each) are built once. Each worker peaks near
# 5 GiB; raise this only with the memory for it.
TEST_WORKERS ?= 2

.PHONY: train test test-fast lint install clean

$(BIN)/.installed: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test]"
	touch $@

install: $(BIN)/.installed

train: $(BIN)/.installed
	$(BIN)/python -m bippo_jax.train $(if $(findstring preset=,$(ARGS)),,preset=cpu) $(ARGS)

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: $(BIN)/.installed lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

test-fast: $(BIN)/.installed lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow" tests

clean:
	rm -rf $(VENV) runs .pytest_cache
