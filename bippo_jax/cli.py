"""``python -m bippo_jax.train key=value ...``: train, print progress, write a run folder.

Every Config field is a key (``python -m bippo_jax.train help`` lists them with their
defaults). Bad input exits with status 2 and a one-line message before anything compiles.
The run folder holds ``config.json`` (the resolved config), ``metrics.csv`` (one row per
seed and update) and ``params.msgpack`` (final parameters and normalizer statistics).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

from bippo_jax.config import Config, ConfigError, make_config, parse_overrides

USAGE = """usage: python -m bippo_jax.train [key=value ...]

Trains BI-PPO (or a baseline) and writes a run folder under out_dir.
Examples:
  python -m bippo_jax.train                       # the default for this machine
  python -m bippo_jax.train env=ant eta=0.3       # Ant, 30% missing (GPU preset on a GPU)
  python -m bippo_jax.train preset=paper env=hopper method=ppo num_seeds=3
"""


def _help_text() -> str:
    lines = [USAGE, "keys (default = the cpu preset):"]
    for field in dataclasses.fields(Config):
        lines.append(f"  {field.name}={field.default}")
    return "\n".join(lines)


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("help", "-h", "--help") for a in argv):
        print(_help_text())
        return 0
    try:
        overrides = parse_overrides(argv)
        overrides.setdefault("preset", "auto")  # gpu on a GPU, cpu otherwise
        config = make_config(overrides)
    except ConfigError as e:
        return _fail(str(e))

    from bippo_jax import run_io

    name = f"{config.env}-{config.method}-{config.mechanism}-eta{config.eta:g}-sigma{config.sigma:g}"
    try:
        run_dir = run_io.make_run_dir(config.out_dir, name)
    except run_io.RunDirError as e:
        return _fail(str(e))
    run_io.write_atomic(f"{run_dir}/config.json", config.to_json())

    import jax
    import numpy as np

    from bippo_jax.train import make_train

    print(
        f"bippo_jax: env={config.env} method={config.method} {config.mechanism} eta={config.eta:g} "
        f"sigma={config.sigma:g} preset={config.preset} seeds={config.num_seeds} "
        f"updates={config.num_updates} x {config.steps_per_update:,} steps on {jax.default_backend()}",
        flush=True,
    )
    print(f"run folder: {run_dir}", flush=True)
    progress = run_io.Progress(config.num_updates, config.steps_per_update, config.log_every)
    train_fn = make_train(config, progress_fn=progress)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds)
    program = jax.jit(jax.vmap(train_fn))

    print("compiling the training program (one jit for the whole run) ...", flush=True)
    start = time.perf_counter()
    compiled = program.lower(keys).compile()
    compile_s = time.perf_counter() - start
    print(f"compiled in {compile_s:.1f}s; training", flush=True)
    start = time.perf_counter()
    state, metrics = compiled(keys)
    metrics = jax.tree.map(np.asarray, jax.block_until_ready(metrics))
    train_s = time.perf_counter() - start
    progress.flush()

    rows = run_io.metrics_rows(metrics, config.num_seeds, config.seed)
    run_io.write_metrics_csv(f"{run_dir}/metrics.csv", rows)
    bad = run_io.first_nonfinite(metrics)
    if bad is None and not all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state.params)):
        bad = ("parameters", config.num_updates)
    if bad is not None:
        metric, update = bad
        print(
            f"error: training went numerically wrong: {metric} is NaN/Inf first at update {update} "
            f"(env step {update * config.steps_per_update:,}); final parameters were not saved",
            file=sys.stderr,
        )
        return 1
    run_io.write_params(f"{run_dir}/params.msgpack", {"params": state.params, "norm": state.norm})

    total_steps = config.num_updates * config.steps_per_update * config.num_seeds
    final = metrics["episode_return"][:, -1]
    summary = {
        "compile_s": round(compile_s, 2),
        "train_s": round(train_s, 2),
        "steps_per_s": round(total_steps / train_s, 1),
        "final_episode_return_per_seed": [round(float(x), 3) for x in final],
        "best_episode_return": round(run_io.best_episode_return(metrics), 3),
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
    }
    run_io.write_atomic(f"{run_dir}/summary.json", json.dumps(summary, indent=2))
    print(
        f"done: {total_steps:,} env steps in {train_s:.1f}s ({summary['steps_per_s']:,.0f} steps/s, "
        f"compile {compile_s:.1f}s); final episode return {np.mean(final):.2f} "
        f"(best {summary['best_episode_return']:.2f}); wrote {run_dir}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
