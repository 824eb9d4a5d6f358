"""Running observation statistics that count only observed entries.

Each dimension keeps its own count, so a dimension that is missing 30% of the time is
averaged over the 70% of steps where it was seen; zeros in missing slots never bias the
mean or shrink the variance. Normalized observations keep zeros in missing slots.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

STD_MIN = 1e-3  # floor on the standard deviation: constant dimensions must not blow up


class NormStats(NamedTuple):
    """Per-dimension count, mean and sum of squared deviations (Chan et al.'s merge)."""

    count: jax.Array  # [D]
    mean: jax.Array  # [D]
    m2: jax.Array  # [D]


def init_stats(dim: int) -> NormStats:
    zeros = jnp.zeros((dim,), jnp.float32)
    return NormStats(count=zeros, mean=zeros, m2=zeros)


def update_stats(stats: NormStats, values: jax.Array, mask: jax.Array) -> NormStats:
    """Merges a batch ``values [N, D]`` whose entries count only where ``mask [N, D]``."""
    weight = mask.astype(jnp.float32).reshape(-1, stats.mean.shape[-1])
    values = values.reshape(weight.shape)
    batch_count = weight.sum(0)
    batch_mean = (weight * values).sum(0) / jnp.maximum(batch_count, 1.0)
    batch_m2 = (weight * (values - batch_mean) ** 2).sum(0)
    total = stats.count + batch_count
    delta = batch_mean - stats.mean
    safe_total = jnp.maximum(total, 1.0)
    mean = stats.mean + delta * batch_count / safe_total
    m2 = stats.m2 + batch_m2 + delta**2 * stats.count * batch_count / safe_total
    return NormStats(count=total, mean=mean, m2=m2)


def std(stats: NormStats) -> jax.Array:
    """Standard deviation per dimension; 1 for a dimension never observed."""
    var = stats.m2 / jnp.maximum(stats.count, 1.0)
    return jnp.where(stats.count > 0, jnp.maximum(jnp.sqrt(var), STD_MIN), 1.0)


def normalize(stats: NormStats, values: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """(x − mean) / std, with zeros kept in missing slots when a mask is given."""
    z = (values - stats.mean) / std(stats)
    return z if mask is None else jnp.where(mask, z, 0.0)


def renormalize(values: jax.Array, old: NormStats, new: NormStats) -> jax.Array:
    """z' = (m_old + s_old z − m_new) / s_new: the same raw value in the new statistics' units."""
    return normalize(new, denormalize(old, values))


def denormalize(stats: NormStats, values: jax.Array) -> jax.Array:
    """mean + std · z: normalized values back in the task's own units."""
    return stats.mean + std(stats) * values
