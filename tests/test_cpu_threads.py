"""Importing bippo_jax avoids jaxlib 0.10's CPU deadlock in concurrent batched LAPACK kernels.

The reproducer: two independent batched Cholesky factorizations (and triangular solves) in one
jitted program. With XLA's default intra-op pool on a 2-core machine it hung in 5 of 5 runs
within a few iterations (every pool worker parked in ``ParallelBatchMap``); after
``import bippo_jax`` it finishes in seconds.
"""

from __future__ import annotations

import os
import subprocess
import sys

REPRODUCER = """
import bippo_jax  # must come before the first JAX computation
import jax, jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

def two_factorizations(a, b, v):
    return (solve_triangular(jnp.linalg.cholesky(a), v, lower=True)
            + solve_triangular(jnp.linalg.cholesky(b), v, lower=True))

step = jax.jit(two_factorizations)
x = jax.random.normal(jax.random.PRNGKey(0), (256, 27, 27))
a = x @ jnp.swapaxes(x, -1, -2) + 27 * jnp.eye(27)
for i in range(300):
    jax.block_until_ready(step(a + i * 1e-6, a + 1.0, jnp.ones((256, 27, 1))))
print("finished")
"""


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "NPROC")}
    return {**env, **extra}


def test_concurrent_batched_cholesky_does_not_deadlock():
    result = subprocess.run(
        [sys.executable, "-c", REPRODUCER], env=_clean_env(), capture_output=True, text=True, timeout=180
    )
    assert result.returncode == 0 and "finished" in result.stdout, result.stderr[-2000:]


def test_a_thread_count_the_user_set_is_kept():
    code = "import os, bippo_jax; print(os.environ['PJRT_NPROC'])"
    result = subprocess.run(
        [sys.executable, "-c", code], env=_clean_env(PJRT_NPROC="3"), capture_output=True, text=True, timeout=120
    )
    assert result.stdout.strip() == "3", result.stderr[-2000:]


def test_importing_after_jax_started_warns_that_the_setting_does_not_apply():
    code = "import jax; jax.numpy.ones(1).block_until_ready(); import bippo_jax"
    result = subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "RuntimeWarning: bippo_jax was imported after JAX started its backends" in result.stderr
