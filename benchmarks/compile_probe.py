"""Our trainer alone under this process's XLA flags: compile time and steps/s per method.

    XLA_FLAGS=--xla_gpu_autotune_level=0 python -m benchmarks.compile_probe --methods bi --out A.json
    python -m benchmarks.compile_probe --methods bi --out B.json

Each method is measured as the benchmark's trainer rows are (``measure.measure_trainer``:
the gpu preset at Brax's sample layout, Ant, 4096 envs, no evaluation; ``--tiny`` for the
CPU's sizes), with JAX's persistent compilation cache in a fresh folder, so compile_s is
a compilation. For comparing XLA flags, which apply to a whole process: run it once per
setting in the same device call. The JSON keeps ``XLA_FLAGS`` next to the rows.
"""

from __future__ import annotations

import argparse
import json
import os

from benchmarks import measure, report


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", default="bi", help="comma-separated, each may carry overrides (bi:key=value)")
    measure.add_trainer_size_arguments(parser)
    parser.add_argument("--out", default=None, help="write the rows and metadata as JSON here")
    args = parser.parse_args(argv)
    sizes, env, num_envs = measure.trainer_sizes(args)
    methods = [m for m in args.methods.split(",") if m]
    for method in methods:
        measure.trainer_config(sizes, method, env, num_envs)  # bad keys fail before compiling

    measure.use_fresh_compilation_cache("compile-probe-jax-cache-")

    flags = os.environ.get("XLA_FLAGS", "")
    meta = report.metadata({"methods": methods, "env": env, "num_envs": num_envs, "xla_flags": flags})
    rows = []
    for method in methods:
        row = measure.measure_trainer(sizes, method, env, num_envs)
        row["xla_flags"] = flags
        rows.append(row)
        print(
            f"{method} [XLA_FLAGS={flags or 'default'}]: compile {row['compile_s']:.1f} s, "
            f"{row['steps_per_s']:,.0f} steps/s",
            flush=True,
        )
        if args.out:  # after every row, so that a call cut short keeps what it measured
            with open(args.out, "w") as f:
                json.dump({**meta, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
