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


def _backends_started() -> bool:
    """Whether JAX has started its backends (after which XLA_FLAGS and PJRT_NPROC are read)."""
    try:
        from jax._src import xla_bridge as _xla_bridge

        return _xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # a jax without this private helper: assume not yet
        return False


if CPU_THREADS_VARIABLE not in _os.environ and "NPROC" not in _os.environ:
    _os.environ[CPU_THREADS_VARIABLE] = "1"
    if _backends_started():
        _warnings.warn(
            f"bippo_jax was imported after JAX started its backends, so {CPU_THREADS_VARIABLE}=1 (which "
            "avoids a jaxlib CPU deadlock in batched Cholesky/QR) does not apply; import bippo_jax first "
            f"or set {CPU_THREADS_VARIABLE}=1 in the environment",
            RuntimeWarning,
            stacklevel=2,
        )


# MuJoCo picks its OpenGL backend when it is first imported, from MUJOCO_GL; its default
# (GLFW) needs a display. On a machine without one, EGL renders offscreen (through the
# NVIDIA driver on a GPU machine, Mesa's software EGL on a CPU-only one), so
# ``evaluate render=`` draws episodes there too. A value the user set is kept.
if (
    "MUJOCO_GL" not in _os.environ
    and _os.uname().sysname == "Linux"
    and not (_os.environ.get("DISPLAY") or _os.environ.get("WAYLAND_DISPLAY"))
):
    _os.environ["MUJOCO_GL"] = "egl"

# GPU compile defaults (measured: benchmarks/results/compile-flags-gpu/). On an H100, BI-PPO's
# train_fn at the headline layout (Ant, 4096 envs, model_epochs=1, autotune 0) compiled in
# 48.0 s instead of 67.0 s with the first two, and ran at 459,926 instead of 415,303 steps/s:
# - XLA compiles matrix products as Triton gemm fusions by default, each its own Triton -> LLVM
#   -> PTX compile; with Triton gemm off they go to cuBLAS, which needs no code generation
#   (alone: compile x0.82 on a shared host).
# - JAX lowers every threefry hash on the GPU as 20 unrolled rounds, inlined at each of the
#   program's ~30 call sites; the kernel lowering makes each one custom call computing the same
#   bits (alone: compile x0.86).
# - XLA's GPU backend did not split this program's code generation over the host's cores on its
#   own; the parallelism flag splits its LLVM module and compiles the parts on that many threads,
#   one per core this process may use (2026-12-22, an H100 host of 16 cores, compile only:
#   37.2 s -> 11.5 s with 16, the same 23,751 HLO instructions; steps/s under it not measured).
# None changes a CPU program or any number a program computes but through XLA's choice of
# matrix-product kernels. XLA reads XLA_FLAGS when JAX starts its backends, so the flags are added
# to the environment here, before that; a setting of any the user made (in XLA_FLAGS or as
# JAX_THREEFRY_GPU_KERNEL_LOWERING) wins, and BIPPO_JAX_GPU_DEFAULTS=0 leaves them all alone.


def _usable_cores() -> int:
    """The cores this process may run on (its affinity where the OS has one, else all)."""
    try:
        return max(len(_os.sched_getaffinity(0)), 1)
    except AttributeError:  # macOS, Windows
        return _os.cpu_count() or 1


GPU_XLA_FLAGS = {
    "xla_gpu_enable_triton_gemm": "false",
    "xla_gpu_force_compilation_parallelism": str(_usable_cores()),
}
GPU_DEFAULTS_VARIABLE = "BIPPO_JAX_GPU_DEFAULTS"


def xla_flag_names(flags: str) -> set[str]:
    """The flag names an XLA_FLAGS string sets: ``"--a=1 --b"`` -> ``{"a", "b"}``.

    Whole names, so that a default is kept off only by the user's own setting of that very
    flag (``--xla_gpu_enable_triton_gemm_any`` does not name ``xla_gpu_enable_triton_gemm``).
    """
    return {token.lstrip("-").split("=", 1)[0] for token in flags.split() if token.startswith("-")}


def missing_xla_flags(flags: str, defaults: dict[str, str]) -> list[str]:
    """``--name=value`` for each default whose flag ``flags`` does not set (the user's wins)."""
    named = xla_flag_names(flags)
    return [f"--{name}={value}" for name, value in defaults.items() if name not in named]


def _apply_gpu_defaults() -> None:
    if _os.environ.get(GPU_DEFAULTS_VARIABLE, "1") == "0":
        return
    import jax as _jax

    user_flags = _os.environ.get("XLA_FLAGS", "")
    added = missing_xla_flags(user_flags, GPU_XLA_FLAGS)
    if added and not _backends_started():
        _os.environ["XLA_FLAGS"] = " ".join([*added, user_flags]).strip()
    elif added and _jax.default_backend() == "gpu":  # too late for XLA_FLAGS; only a GPU cares
        _warnings.warn(
            f"bippo_jax was imported after JAX started its backends, so its GPU compile defaults "
            f"{' '.join(added)} do not apply; import bippo_jax first, or set them in XLA_FLAGS",
            RuntimeWarning,
            stacklevel=3,
        )
    if "JAX_THREEFRY_GPU_KERNEL_LOWERING" not in _os.environ:
        _jax.config.update("jax_threefry_gpu_kernel_lowering", True)


_apply_gpu_defaults()


def __getattr__(name: str):
    # Imported on first use, so that importing bippo_jax sets the variable above before JAX loads.
    if name == "load_policy":
        from bippo_jax.inference import load_policy

        return load_policy
    raise AttributeError(f"module 'bippo_jax' has no attribute {name!r}")
