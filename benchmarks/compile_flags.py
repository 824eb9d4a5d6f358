"""Compile time and steps/s of our trainer under several XLA flag sets, one process per set.

    python -m benchmarks.compile_flags --methods bi:model_epochs=1 --out DIR \\
        --base=--xla_gpu_autotune_level=0 \\
        --set no_unroll=--xla_gpu_enable_while_loop_unrolling=WHILE_LOOP_UNROLLING_NO_UNROLL \\
        --set cheap_llvm=--xla_llvm_disable_expensive_passes=true \\
        --set threefry_kernel=JAX_THREEFRY_GPU_KERNEL_LOWERING=1

XLA reads ``XLA_FLAGS`` once per process, when it starts its backend, so each flag set runs
``benchmarks.compile_probe`` in a process of its own. Each process gets the base flags plus
that set's flags (an upper-case ``NAME=VALUE`` among them is an environment variable, for
JAX's own options: ``lane_environment``), and a fresh compilation cache, so its compile_s is a compilation. The set
``base`` (the base flags alone) always runs first, as the reference. ``--lanes N`` runs N
processes at a time. Their compiles share the host's cores, and their timed updates share
the device, so use lanes > 1 only where the host has cores to spare, and read the steps/s
of concurrent lanes as approximate. JAX preallocates 75% of a GPU's memory per process, so
with lanes > 1 each process is given ``XLA_PYTHON_CLIENT_MEM_FRACTION`` = 0.9 / lanes
(``lane_environment``) unless the caller set it. Each set's JSON goes to ``DIR/<name>.json``, and the
table (compile s and steps/s per set and method, and compile as a ratio to ``base``) is
printed last and written to ``DIR/table.md``.

Every process imports bippo_jax, whose GPU compile defaults (``bippo_jax/__init__.py``: Triton
gemm off, the threefry kernel lowering) then hold in every set, the base included, unless a set
says otherwise; ``--base=BIPPO_JAX_GPU_DEFAULTS=0`` compares against XLA's and JAX's own defaults.

``--parts train_fn`` (any of ``compile_probe``'s parts) compiles without running anything,
so the processes take next to no device memory or time: a comparison of compile times that
can share a device with other work (its compile times then share the host's cores too).

An unknown flag makes XLA abort its process; that set's row then reports the process's exit
status and the tail of its log instead of numbers.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import re
import subprocess
import sys

from benchmarks import compile_probe, measure

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_VARIABLE = re.compile(r"^[A-Z][A-Z0-9_]*=")


def parse_set(spec: str) -> tuple[str, str]:
    """``name=flags`` -> (name, flags); the name becomes a file name, so it is checked."""
    name, sep, flags = spec.partition("=")
    if not sep or not _NAME.match(name) or name == "base":
        raise ValueError(f"--set {spec!r}: expected NAME=FLAGS with NAME of letters, digits, '_' or '-' (not 'base')")
    return name, flags.strip()


def lane_environment(flags: str, lanes: int, environ: dict[str, str]) -> dict[str, str]:
    """The environment of one set's process: ``flags`` as XLA_FLAGS and a share of the GPU.

    A token ``NAME=VALUE`` with an upper-case NAME (``JAX_THREEFRY_GPU_KERNEL_LOWERING=1``)
    is an environment variable of that process, not an XLA flag: JAX reads its own options
    (``jax_...``) from such variables, so a set can compare those too. Without a share, the
    second of two concurrent processes could not preallocate its 75%.
    """
    tokens = flags.split()
    variables = dict(t.split("=", 1) for t in tokens if _VARIABLE.match(t))
    env = {**environ, **variables, "XLA_FLAGS": " ".join(t for t in tokens if not _VARIABLE.match(t))}
    if lanes > 1 and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in environ:
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.9 / lanes:.2f}"
    return env


def run_set(name: str, flags: str, env: dict[str, str], probe_args: list[str], out_dir: str, timeout_s: float) -> dict:
    """One compile_probe process in ``env`` (made from ``flags``); its rows, or its exit status and log tail."""
    path = os.path.join(out_dir, f"{name}.json")
    log = os.path.join(out_dir, f"{name}.log")
    if os.path.exists(path):  # a JSON left by an earlier run must not stand in for this one's
        os.remove(path)
    command = [sys.executable, "-u", "-m", "benchmarks.compile_probe", *probe_args, "--out", path]
    with open(log, "w") as f:
        try:
            rc = subprocess.run(command, env=env, stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    rows = []
    if os.path.exists(path):
        with open(path) as f:
            rows = json.load(f)["rows"]
    with open(log) as f:
        tail = f.read()[-600:]
    return dict(name=name, flags=flags, rc=rc, rows=rows, log_tail=None if rows else tail)


def table(results: list[dict]) -> str:
    """Markdown: one line per flag set and method (or method/part, with ``--parts``); compile as
    a ratio to the base set's. A compile-only row (``--parts``) has no steps/s: its optimized
    module's instruction count stands there instead."""
    base = {r["name"]: r["compile_s"] for r in next((x["rows"] for x in results if x["name"] == "base"), [])}
    lines = ["| set | flags | method | compile s | × base | steps/s |", "|---|---|---|---|---|---|"]
    for result in results:
        if not result["rows"]:
            lines.append(f"| {result['name']} | `{result['flags']}` | — | failed (rc {result['rc']}) | | |")
        for row in result["rows"]:
            ratio = row["compile_s"] / base[row["name"]] if row["name"] in base else float("nan")
            if "steps_per_s" in row:
                speed = f"{row['steps_per_s']:,.0f}"
            else:
                speed = f"— ({row['hlo_instructions']:,} HLO instructions)"
            cells = (
                result["name"],
                f"`{result['flags']}`",
                row["name"],
                f"{row['compile_s']:.1f}",
                f"{ratio:.2f}",
                speed,
            )
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", default="bi", help="passed to compile_probe")
    parser.add_argument("--base", default="", help="XLA flags of every set (the reference set 'base' has only these)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=FLAGS", help="a flag set, repeatable")
    parser.add_argument("--lanes", type=int, default=1, help="processes at a time (see the module docstring)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per process")
    parser.add_argument(
        "--parts",
        default=None,
        help="passed to compile_probe: compile these parts only (e.g. train_fn), nothing runs on the device",
    )
    measure.add_trainer_size_arguments(parser)  # passed on to compile_probe
    parser.add_argument("--out", required=True, help="a folder for the JSON, logs and table")
    args = parser.parse_args(argv)
    try:
        sets = [("base", "")] + [parse_set(s) for s in args.set]
    except ValueError as error:
        parser.error(str(error))
    names = [n for n, _ in sets]
    if len(set(names)) != len(names):
        parser.error(f"--set names must differ; got {names}")
    if args.lanes < 1:
        parser.error(f"--lanes {args.lanes}: must be at least 1")
    try:
        compile_probe.parse_parts(args.parts)
    except ValueError as error:
        parser.error(str(error))
    os.makedirs(args.out, exist_ok=True)
    probe_args = ["--methods", args.methods] + (["--tiny"] if args.tiny else [])
    probe_args += ["--env", args.env] if args.env else []
    probe_args += ["--num-envs", str(args.num_envs)] if args.num_envs else []
    probe_args += ["--parts", args.parts] if args.parts else []
    with concurrent.futures.ThreadPoolExecutor(args.lanes) as pool:
        futures = []
        for name, flags in sets:
            flags = f"{args.base} {flags}".strip()
            env = lane_environment(flags, args.lanes, dict(os.environ))
            futures.append(pool.submit(run_set, name, flags, env, probe_args, args.out, args.timeout))
        results = [f.result() for f in futures]
    text = table(results)
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write(text + "\n")
    for result in results:
        if result["log_tail"]:
            print(f"== {result['name']} (rc {result['rc']}):\n{result['log_tail']}")
    print(text, flush=True)
    return 0 if all(r["rows"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
