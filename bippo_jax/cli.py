"""``python -m bippo_jax.train key=value ...``: train, print progress, write a run folder.

Every Config field is a key (``python -m bippo_jax.train help`` lists them with their
defaults); ``resume=RUN_DIR`` continues a run from its latest checkpoint. Bad input exits
with status 2 and a one-line message before anything compiles. The run folder holds
``config.json`` (the resolved config), ``metrics.csv`` (one row per seed and update),
TensorBoard event files, ``checkpoints/`` (full-state checkpoints) and ``params.msgpack``
(final parameters and normalizer statistics); ``bippo_jax.runner`` runs the training.
"""

from __future__ import annotations

import os
import sys

from bippo_jax.config import ConfigError, make_config, parse_overrides, resume_config
from bippo_jax.config_docs import help_text

USAGE = """usage: python -m bippo_jax.train [key=value ...]
       python -m bippo_jax.train resume=RUN_DIR [total_steps=N ...]

Trains BI-PPO (or a baseline) and writes a run folder under out_dir, with a full-state
checkpoint every checkpoint_every updates. resume=RUN_DIR continues a run from its latest
checkpoint with the checkpoint's config; only total_steps, log_every, checkpoint_every,
keep_checkpoints, tensorboard, wandb and out_dir may be changed then. Ctrl-C (SIGINT) or SIGTERM
saves a checkpoint and exits with status 130 or 143. A run whose arrays cannot fit in the
device's free memory is refused before compiling (BIPPO_SKIP_MEMORY_CHECK=1 skips the check).
Examples:
  python -m bippo_jax.train                       # the default for this machine
  python -m bippo_jax.train env=ant eta=0.3       # Ant, 30% missing (GPU preset on a GPU)
  python -m bippo_jax.train preset=paper env=hopper method=ppo num_seeds=3
  python -m bippo_jax.train resume=runs/hopper-bi-mar-eta0.2-sigma0.1-20261214-020000
"""


def _help_text() -> str:
    return USAGE + "\n" + help_text()


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def _resume_config(run_dir: str, overrides: dict[str, str]):
    """The latest checkpoint of ``run_dir`` and the resumed config (ConfigError if they don't fit)."""
    from bippo_jax import checkpoint
    from bippo_jax.parallel import resolve_num_devices

    try:
        latest = checkpoint.find(run_dir, "latest")
    except checkpoint.CheckpointError as e:
        raise ConfigError(f"resume={run_dir!r}: {e}") from None
    try:
        meta = checkpoint.read_meta(latest.path)
    except checkpoint.CheckpointError as e:
        earlier = checkpoint.list_checkpoints(run_dir)[:-1]
        hint = f"; move {latest.path} aside to resume from update {earlier[-1].update}" if earlier else ""
        raise ConfigError(f"resume={run_dir!r}: {e}{hint}") from None
    config = resume_config(meta["config"], overrides)
    devices = resolve_num_devices(config.num_devices, config.num_envs)
    if meta.get("devices", devices) != devices:  # checkpoints before 2026-12-24 do not say
        raise ConfigError(
            f"resume={run_dir!r}: the run trained on {meta['devices']} device(s) and would continue on {devices}; "
            f"a different split changes the order of the cross-device sums, so it would not continue bit for bit. "
            f"Resume where {meta['devices']} device(s) are visible"
        )
    if latest.update > config.num_updates:
        raise ConfigError(
            f"resume: the checkpoint is at update {latest.update}, beyond total_steps={config.total_steps} "
            f"({config.num_updates} updates); give a larger total_steps"
        )
    return latest, config


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("help", "-h", "--help") for a in argv):
        print(_help_text())
        return 0
    # Multi-host: join the cluster before anything asks JAX for its devices.
    from bippo_jax.parallel import initialize_distributed, resolve_num_devices

    initialize_distributed()
    try:
        overrides = parse_overrides(argv)
        resume_dir = overrides.pop("resume", None)
        if resume_dir is None:
            overrides.setdefault("preset", "auto")  # gpu on a GPU, cpu otherwise
            latest, config = None, make_config(overrides)
        else:
            latest, config = _resume_config(resume_dir, overrides)
        num_devices = resolve_num_devices(config.num_devices, config.num_envs)
        if os.environ.get("BIPPO_SKIP_MEMORY_CHECK") != "1":
            from bippo_jax import memory

            memory.check_fits(config, num_devices)  # traced shapes only: seconds, before the compile
    except ConfigError as e:
        return _fail(str(e))

    from bippo_jax import run_io

    mechanism = f"burst{config.burst_length:g}" if config.mechanism == "burst" else config.mechanism
    try:
        if resume_dir is None:
            name = f"{config.env.replace(':', '-')}-{config.method}-{mechanism}-eta{config.eta:g}-sigma{config.sigma:g}"
            run_dir = run_io.make_run_dir(config.out_dir, name)
        else:
            run_dir = run_io.check_writable(resume_dir)
        run_io.write_atomic(f"{run_dir}/config.json", config.to_json())
    except OSError as e:
        return _fail(str(e))

    import jax

    from bippo_jax import runner

    print(
        f"bippo_jax: env={config.env} method={config.method} {mechanism} eta={config.eta:g} "
        f"sigma={config.sigma:g} preset={config.preset} seeds={config.num_seeds} "
        f"updates={config.num_updates} x {config.steps_per_update:,} steps on {jax.default_backend()}",
        flush=True,
    )
    print(f"run folder: {run_dir}", flush=True)
    return runner.train(config, run_dir, resume=latest)


if __name__ == "__main__":
    raise SystemExit(main())
