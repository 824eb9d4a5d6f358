"""Test-wide settings, applied before any test imports JAX.

On the CPU the suite is bound by XLA compile time (every tiny training compiles a whole
program around an MJX step), not by run time. Two XLA flags cut it, and change generated
code, not the math (no threshold depends on them):

- LLVM's optimization level 0 halves the compile time of those programs (e.g. 34 s -> 18 s
  for a tiny inverted-pendulum trainer on the 2-core machine) and slows their few seconds
  of running a little.
- XLA's older CPU loop emitters instead of its new fusion emitters: on top of level 0, a
  tiny BI-PPO train_fn on MJX compiled in 23.3 s instead of 45.9 s, and its env step alone
  in 5.6 s instead of 12.0 s (jaxlib 0.10.2, 2-core VM; `benchmarks/results/
  cpu-compile-flags-2026-12-17.md`). The flag exists in the jaxlib that constraints.txt pins
  (0.10.2) and not in 0.11.2 (XLA aborts on a flag it does not know; seen on the GPU machine
  in the 2026-12-17 run), so it is set only for a jaxlib older than 0.11.

A user's own XLA_FLAGS are kept and win.
"""

from __future__ import annotations

import importlib.metadata
import os

# bippo_jax's import sets its own environment defaults (PJRT_NPROC, the GPU compile flags)
# and starts no JAX backend, so XLA_FLAGS below still takes effect.
from bippo_jax import missing_xla_flags

_FAST_COMPILE = {"xla_backend_optimization_level": "0"}
if tuple(int(p) for p in importlib.metadata.version("jaxlib").split(".")[:2]) < (0, 11):
    _FAST_COMPILE["xla_cpu_use_fusion_emitters"] = "false"
_user_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join([*missing_xla_flags(_user_flags, _FAST_COMPILE), _user_flags]).strip()

# Under ``make test``'s worker processes (pytest-xdist, whole files per worker) a long file
# collected last would run alone at the end. These files each compile several programs
# (30–180 s cold on 2 cores), so they go first; the rest, quick, fill in behind them.
SLOWEST_FIRST = (
    "test_train.py",
    "test_evaluate.py",
    "test_advantages.py",
    "test_checkpoint.py",
    "test_baselines_train.py",
    "test_throughput.py",
    "test_data_parallel.py",
    "test_model_epochs.py",
    "test_signals.py",
    "test_recorded_updates.py",
    "test_kfac.py",
    "test_playground.py",
    "test_envs.py",
    "test_mjx_linesearch.py",
    "test_physics_precision.py",
)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a file that compiles several programs (make test-fast leaves it out)")


def pytest_collection_modifyitems(items):
    import pytest

    for item in items:  # the slow files: what `make test-fast` (-m "not slow") leaves out
        if item.path.name in SLOWEST_FIRST:
            item.add_marker(pytest.mark.slow)

    def rank(item):
        name = item.path.name
        return SLOWEST_FIRST.index(name) if name in SLOWEST_FIRST else len(SLOWEST_FIRST)

    items.sort(key=rank)  # stable: the order inside a file is kept
