"""Data parallelism: the environment batch split over devices, everything else replicated.

The training program is unchanged; ``jax.jit`` partitions it (GSPMD) from sharding
constraints on the arrays that carry an environment axis: the env carry (states, pending
observations, agent states) and the rollout's transitions are split along that axis over a
1-D ``Mesh`` named ``data``; parameters, optimizer state and normalizer statistics stay
replicated. Means over the batch (losses, hence gradients; normalizer and advantage
statistics) become cross-device reductions that XLA inserts, so gradients are averaged
over devices and a run on n devices computes what one device computes with the same total
envs, up to the order of float additions.

Multi-host: ``initialize_distributed()`` calls ``jax.distributed.initialize()`` when the
standard variables are set (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``; or a cluster JAX detects, e.g. SLURM), so ``jax.devices()`` then
lists every host's devices and the same program spans them.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from bippo_jax.config import ConfigError

AXIS = "data"
_DISTRIBUTED_VARIABLES = ("JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE")


def initialize_distributed() -> bool:
    """Starts multi-host JAX if the environment describes a cluster; returns whether it did."""
    if not any(os.environ.get(name) for name in _DISTRIBUTED_VARIABLES):
        return False
    jax.distributed.initialize()
    return True


def resolve_num_devices(requested: int, num_envs: int) -> int:
    """``num_devices`` of the config (0 = every device JAX sees, on all hosts), checked
    against the devices there are and against ``num_envs``, which must split evenly."""
    available = jax.device_count()
    if requested > available:
        raise ConfigError(f"num_devices={requested}: only {available} {jax.devices()[0].platform} device(s) available")
    num_devices = requested or available
    if num_envs % num_devices:
        raise ConfigError(
            f"num_envs={num_envs} does not split over num_devices={num_devices} devices; "
            "choose a num_envs divisible by the device count"
        )
    return num_devices


def make_mesh(num_devices: int) -> Mesh:
    return Mesh(np.asarray(jax.devices()[:num_devices]), (AXIS,))


def split_envs(tree, mesh: Mesh, axis: int = 0):
    """Constrains every array leaf of ``tree`` to be split over devices along ``axis``
    (the environment axis; leaves with fewer dimensions are replicated)."""

    def constrain(x):
        if not hasattr(x, "ndim") or x.ndim <= axis:
            return x
        spec = PartitionSpec(*([None] * axis + [AXIS]))
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))

    return jax.tree.map(constrain, tree)
