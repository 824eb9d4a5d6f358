"""``import bippo_jax`` sets its GPU compile defaults, unless the user set them first.

Each case imports bippo_jax in a fresh interpreter (the defaults act at import, before JAX
starts its backends) and reads back what XLA and JAX will use; nothing compiles.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

READ_BACK = """
import json, os
import bippo_jax, jax
print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS", ""),
                  "threefry": jax.config.jax_threefry_gpu_kernel_lowering}))
"""
VARIABLES = ("XLA_FLAGS", "JAX_THREEFRY_GPU_KERNEL_LOWERING", "BIPPO_JAX_GPU_DEFAULTS")
# One compile thread per core the test process (and so its child) may run on.
PARALLEL_FLAG = f"--xla_gpu_force_compilation_parallelism={len(os.sched_getaffinity(0))}"
DEFAULT_FLAGS = f"--xla_gpu_enable_triton_gemm=false {PARALLEL_FLAG}"


def read_back(**environment: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in VARIABLES}
    result = subprocess.run(
        [sys.executable, "-c", READ_BACK], env={**env, **environment}, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "environment, flags, threefry",
    [
        ({}, DEFAULT_FLAGS, True),
        # The user's flags are kept, after the default.
        (
            {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false"},
            DEFAULT_FLAGS + " --xla_cpu_enable_fast_math=false",
            True,
        ),
        # A flag whose name merely contains the default's is another flag: the default stays.
        (
            {"XLA_FLAGS": "--xla_gpu_enable_triton_gemm_any=true"},
            DEFAULT_FLAGS + " --xla_gpu_enable_triton_gemm_any=true",
            True,
        ),
        # A choice the user made wins; the defaults they did not set are still added.
        (
            {"XLA_FLAGS": "--xla_gpu_enable_triton_gemm=true", "JAX_THREEFRY_GPU_KERNEL_LOWERING": "0"},
            f"{PARALLEL_FLAG} --xla_gpu_enable_triton_gemm=true",
            False,
        ),
        (
            {"XLA_FLAGS": "--xla_gpu_force_compilation_parallelism=3"},
            "--xla_gpu_enable_triton_gemm=false --xla_gpu_force_compilation_parallelism=3",
            True,
        ),
        # And the defaults can be switched off as a whole.
        ({"BIPPO_JAX_GPU_DEFAULTS": "0"}, "", False),
    ],
)
def test_import_sets_the_gpu_compile_defaults_unless_the_user_chose(environment, flags, threefry):
    assert read_back(**environment) == {"xla_flags": flags, "threefry": threefry}


def test_xla_flag_names_reads_whole_names():
    from bippo_jax import xla_flag_names

    assert xla_flag_names("--a=1  --b_c --a_d=x=y junk") == {"a", "b_c", "a_d"}
    assert xla_flag_names("") == set()


def test_missing_xla_flags_keeps_the_users_setting():
    from bippo_jax import missing_xla_flags

    defaults = {"a": "0", "b": "1"}
    assert missing_xla_flags("--a=5 --b_c=2", defaults) == ["--b=1"]
    assert missing_xla_flags("", defaults) == ["--a=0", "--b=1"]


def test_experiment_summaries_record_the_xla_flags_in_force():
    """A summary's timings depend on XLA_FLAGS (command buffers, autotuning): ``run_header``
    records them as the backends read them, the user's flag after bippo_jax's defaults."""
    script = "import json, bippo_jax, benchmarks.report as r; print(json.dumps(r.run_header()))"
    env = {k: v for k, v in os.environ.items() if k not in VARIABLES}
    env["XLA_FLAGS"] = "--xla_cpu_enable_fast_math=false"
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    header = json.loads(result.stdout.strip().splitlines()[-1])
    assert header["xla_flags"] == DEFAULT_FLAGS + " --xla_cpu_enable_fast_math=false"
    assert {"date", "device", "jax", "git_commit"} <= set(header)
    assert header["matmul_precision"] == "default"


def test_experiment_summaries_record_the_matmul_precision():
    """A GPU run at ``JAX_DEFAULT_MATMUL_PRECISION=highest`` (full float32 products instead of
    TF32) is another experiment: its summary says so."""
    script = "import json, bippo_jax, benchmarks.report as r; print(json.dumps(r.run_header()))"
    env = {k: v for k, v in os.environ.items() if k not in VARIABLES}
    env["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads(result.stdout.strip().splitlines()[-1])["matmul_precision"] == "highest"
