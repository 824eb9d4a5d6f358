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

.PHONY: train test lint install clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

install: $(BIN)/.installed

train: $(BIN)/.installed
	$(BIN)/python -m bippo_jax.train preset=cpu $(ARGS)

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: $(BIN)/.installed lint
	$(BIN)/python -m pytest -q tests

clean:
	rm -rf $(VENV) runs .pytest_cache
