"""Test-wide settings, applied before any test imports JAX.

On the CPU the suite is bound by XLA compile time (every tiny training compiles a whole
program around an MJX step), not by run time. LLVM's optimization level 0 halves the
compile time of those programs (e.g. 34 s -> 18 s for a tiny inverted-pendulum trainer on
the 2-core machine) and slows their few seconds of running a little. It changes generated
code, not the math: no threshold depends on it. A user's own XLA_FLAGS are kept and win.
"""

from __future__ import annotations

import os

_FAST_COMPILE = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{_FAST_COMPILE} {os.environ.get('XLA_FLAGS', '')}".strip()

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
)


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return SLOWEST_FIRST.index(name) if name in SLOWEST_FIRST else len(SLOWEST_FIRST)

    items.sort(key=rank)  # stable: the order inside a file is kept
