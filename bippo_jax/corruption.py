"""Observation corruption: x_t = (s_t + ε_t) ⊙ w_t (paper §"Generative Model").

ε_t ~ N(0, Σε) with √Σε = σ·0.01·I, and a fresh missing mask w_t ∈ {0, 1}^D every step
(dynamic missingness; 1 = observed). Missing slots hold zeros and are marked by the dense
mask, so shapes never change and no NaN is ever produced.

Mechanisms (``mechanism`` is static; η, σ and the burst length L are array leaves):
- ``mcar``: w_i ~ Bernoulli(1 − η), independently.
- ``mar`` (the paper's experiment): P(w_i = 1) = (1 − min(g(x̄ᵀβ1,i + aᵀβ2,i + β3,i), ζ))·(1 − ζ),
  g = sigmoid, β ~ N(0, 1) drawn once per run, and η = 1 − (1 − ζ)² is the user-facing
  maximum missing ratio (ζ = 1 − √(1 − η)). The paper conditions on "the available part"
  of the *current* observation, which is circular (the mask decides what is available).
  We condition on the **previous** observation x̄ = x_{t−1} (zeros where it was missing)
  and the previous action a_{t−1}: the mechanism stays causal and MAR, since it depends
  only on values the agent has already seen. Both are zero at an episode's first step.
- ``burst`` (sensor failures that last): each dimension's sensor is a two-state Markov
  chain (working ↔ failed). At an episode's first step it fails with probability η; after
  that, with probability 1/L its state is redrawn (failed with probability η), otherwise it
  keeps the previous step's state:

      P(w_t,i = 0 | w_{t−1,i}) = (1 − 1/L)·[w_{t−1,i} = 0] + η/L.

  The chain starts in, and keeps, its stationary law: P(w_t,i = 0) = η at every step. Its
  lag-k correlation is (1 − 1/L)^k, a failure lasts on average L/(1 − η) steps and the
  sensor works on average L/η steps between failures. L = 1 redraws every step: exactly
  ``mcar``. (L is the mean time between redraws rather than the mean failure length so
  that L = 1 is MCAR; MCAR's own failures last 1/(1 − η) steps on average.)
- ``dead`` (a sensor that is broken for the whole episode): at an episode's first step each
  dimension fails with probability η and stays as it is until the episode ends: ``burst``
  with L = ∞. The noise ε_t is still drawn every step.

All functions are unbatched (one environment); the trainer vmaps them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

NOISE_SCALE = 0.01  # √Σε = σ · NOISE_SCALE · I, as in the paper
MECHANISMS = ("mcar", "mar", "burst", "dead")  # config.MECHANISMS (config imports no JAX)
PERSISTENT = ("burst", "dead")  # whose mask depends on the previous one


class MarCoefficients(NamedTuple):
    """β of the MAR mechanism, drawn once per run: x̄ᵀβ1 + aᵀβ2 + β3 gives one logit per dim."""

    obs: jax.Array  # β1 [D, D]: column i weighs the previous observation for dimension i
    action: jax.Array  # β2 [A, D]
    bias: jax.Array  # β3 [D]


def init_mar_coefficients(key: jax.Array, obs_dim: int, action_dim: int) -> MarCoefficients:
    """Draws β1, β2, β3 ~ N(0, 1)."""
    k_obs, k_act, k_bias = jax.random.split(key, 3)
    return MarCoefficients(
        obs=jax.random.normal(k_obs, (obs_dim, obs_dim)),
        action=jax.random.normal(k_act, (action_dim, obs_dim)),
        bias=jax.random.normal(k_bias, (obs_dim,)),
    )


def noise_std(sigma: jax.Array) -> jax.Array:
    """Standard deviation of the additive noise, σ·0.01."""
    return sigma * NOISE_SCALE


def mar_zeta(eta: jax.Array) -> jax.Array:
    """ζ such that the maximum missing probability 1 − (1 − ζ)² equals η."""
    return 1.0 - jnp.sqrt(1.0 - eta)


def missing_probability(
    mechanism: str,
    eta: jax.Array,
    prev_obs: jax.Array,
    prev_action: jax.Array,
    coefficients: MarCoefficients,
    prev_mask: jax.Array | None = None,
    first: jax.Array | bool = True,
    burst_length: jax.Array | float | None = None,
) -> jax.Array:
    """P(w_i = 0) for each dimension [D], given x̄ = x_{t−1} [D] and a_{t−1} [A] (``mar``), or
    the previous mask w_{t−1} [D], whether this is an episode's first step and L (``burst``,
    ``dead``: L = ∞)."""
    obs_dim = prev_obs.shape[-1]
    if mechanism == "mcar":
        return jnp.full((obs_dim,), eta, dtype=prev_obs.dtype)
    if mechanism == "mar":
        zeta = mar_zeta(eta)
        logits = prev_obs @ coefficients.obs + prev_action @ coefficients.action + coefficients.bias
        p_observed = (1.0 - jnp.minimum(jax.nn.sigmoid(logits), zeta)) * (1.0 - zeta)
        return 1.0 - p_observed
    if mechanism in PERSISTENT:
        if prev_mask is None:
            raise ValueError(f"mechanism {mechanism!r} needs the previous mask (prev_mask)")
        redraw = 0.0 if mechanism == "dead" else 1.0 / burst_length
        was_missing = jnp.logical_not(prev_mask).astype(prev_obs.dtype)
        p_later = (1.0 - redraw) * was_missing + redraw * eta
        return jnp.where(first, jnp.full((obs_dim,), eta, dtype=prev_obs.dtype), p_later)
    raise ValueError(f"unknown missing mechanism {mechanism!r}; allowed: {', '.join(MECHANISMS)}")


def corrupt(
    key: jax.Array, clean_obs: jax.Array, p_missing: jax.Array, sigma: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Samples (x_t, w_t): noisy observation with zeros in missing slots [D], mask [D] (bool)."""
    k_mask, k_noise = jax.random.split(key)
    mask = jax.random.uniform(k_mask, clean_obs.shape) >= p_missing
    noisy = clean_obs + noise_std(sigma) * jax.random.normal(k_noise, clean_obs.shape)
    return jnp.where(mask, noisy, 0.0), mask
