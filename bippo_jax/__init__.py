"""bippo_jax: Belief-Imputation PPO for incomplete and noisy observations, on Brax/MJX.

Entry points: ``bippo_jax.config.make_config``, ``bippo_jax.train.make_train``,
``bippo_jax.load_policy(run_dir)`` (a trained policy for inference) and the command line
``python -m bippo_jax.train``. The belief filter's public functions are
``bippo_jax.belief.kalman_update`` and ``bippo_jax.belief.masked_log_likelihood``.
"""

import os as _os
import warnings as _warnings

__version__ = "0.1.0"

# jaxlib 0.10's CPU LAPACK kernels (batched Cholesky, QR, triangular solve) split their batch
# over XLA's intra-op thread pool and wait for it from a worker of that same pool. When two
# such kernels run concurrently and the pool has no idle worker left, every worker waits on
# the others forever: a vmapped BI-PPO run (batched Cholesky in the filter, batched QR in the
# orthogonal initializers) hung this way on a 2-core machine, at 0% CPU. With a pool of one
# thread XLA runs the kernels inline and the deadlock cannot occur; on 2 cores it cost
# nothing measurable (tests/test_cpu_threads.py has the reproducer). The variable only sizes
# the CPU client's pool (GPU work is unaffected) and is read when JAX first starts a backend,
# so it must be set before any JAX computation; a value the user set is kept.
CPU_THREADS_VARIABLE = "PJRT_NPROC"
if CPU_THREADS_VARIABLE not in _os.environ and "NPROC" not in _os.environ:
    _os.environ[CPU_THREADS_VARIABLE] = "1"
    try:
        from jax._src import xla_bridge as _xla_bridge

        if _xla_bridge.backends_are_initialized():
            _warnings.warn(
                f"bippo_jax was imported after JAX started its backends, so {CPU_THREADS_VARIABLE}=1 (which "
                "avoids a jaxlib CPU deadlock in batched Cholesky/QR) does not apply; import bippo_jax first "
                f"or set {CPU_THREADS_VARIABLE}=1 in the environment",
                RuntimeWarning,
                stacklevel=2,
            )
    except (ImportError, AttributeError):  # a jax without this private helper: nothing to check
        pass


def __getattr__(name: str):
    # Imported on first use, so that importing bippo_jax sets the variable above before JAX loads.
    if name == "load_policy":
        from bippo_jax.inference import load_policy

        return load_policy
    raise AttributeError(f"module 'bippo_jax' has no attribute {name!r}")
