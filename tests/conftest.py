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
