"""How much device memory a run needs, estimated before anything compiles.

The run's arrays are traced, not computed (``jax.eval_shape``): the trainer's state for one
seed (environments, the imputers' carried state, parameters, optimizer, normalizers) and
one agent step's stored transition. Per device:

    state  = num_seeds · (env carry / d + the rest)
    rollout = num_seeds · unroll_length · transition / d · ROLLOUT_COPIES
    eval   = num_seeds · num_eval_envs · env carry per env          (when eval_every > 0)

with d the devices the environments are split over. ``ROLLOUT_COPIES`` counts the stored
transitions and the update's own copy of them (re-filtered beliefs, normalized inputs,
advantages). XLA's temporaries for one minibatch (activations, gradients) are small
against these at the sizes that matter; the estimate is a floor, so a run it refuses
cannot fit, while one it admits may still need more.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import numpy as np

from bippo_jax.config import Config, ConfigError

ROLLOUT_COPIES = 2
GIB = 2**30


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Bytes per device: ``state`` + ``rollout`` + ``evaluation`` = ``total``."""

    state: int
    rollout: int
    evaluation: int

    @property
    def total(self) -> int:
        return self.state + self.rollout + self.evaluation


def nbytes(tree: Any) -> int:
    """Bytes of every array leaf of ``tree`` (shapes and dtypes; arrays or ShapeDtypeStructs)."""
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def estimate(config: Config, num_devices: int = 1) -> Estimate:
    """The run's device memory per device, from traced shapes (seconds for an MJX task, no compile)."""
    from bippo_jax.rollout import env_step
    from bippo_jax.train import make_trainer

    trainer = make_trainer(dataclasses.replace(config, eval_every=0))
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(trainer.init, key)

    def one_step(s, key):
        # what the trainer's rollout keeps (make_trainer: ``separate``, ``reads_rollout_states``)
        reads_states = config.refilter == "rollout" and not trainer.agent.imputer.trains_through_state
        kept = dict(keep_policy_input=config.model_epochs > 0, keep_state_before=reads_states)
        _, (transition, _) = env_step(trainer.env, trainer.agent, s.params, s.norm, s.setting, s.env, key, **kept)
        return transition

    transition = jax.eval_shape(one_step, state, key)
    env_carry = nbytes(state.env)
    rest = nbytes(state) - env_carry
    seeds = config.num_seeds
    per_env = env_carry / config.num_envs
    evaluation = seeds * config.num_eval_envs * per_env if config.eval_every > 0 else 0
    return Estimate(
        state=int(seeds * (env_carry / num_devices + rest)),
        rollout=int(seeds * config.unroll_length * nbytes(transition) / num_devices * ROLLOUT_COPIES),
        evaluation=int(evaluation),
    )


def available(device: jax.Device | None = None) -> int | None:
    """Bytes the device may allocate: XLA's limit on an accelerator, the host's available
    memory on the CPU; None where neither is known."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits(config: Config, num_devices: int = 1, limit: int | None = None) -> Estimate:
    """ConfigError with the estimate and the keys that drive it if the run cannot fit in
    ``limit`` bytes per device (default: ``available()``); returns the estimate."""
    need = estimate(config, num_devices)
    limit = available() if limit is None else limit
    if limit is not None and need.total > limit:
        raise ConfigError(
            f"the run needs at least {need.total / GIB:.1f} GiB per device ({need.state / GIB:.1f} state, "
            f"{need.rollout / GIB:.1f} rollout buffers, {need.evaluation / GIB:.1f} evaluation) and "
            f"{limit / GIB:.1f} GiB are free on {jax.devices()[0].device_kind}: lower num_envs={config.num_envs}, "
            f"unroll_length={config.unroll_length}, num_seeds={config.num_seeds} or "
            f"num_eval_envs={config.num_eval_envs}, or split the envs over more devices (num_devices)"
        )
    return need
