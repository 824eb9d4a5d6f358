"""The action distribution: a diagonal Gaussian over u, and how u becomes the env's action.

Two parameterizations (``config.policy``):

``gaussian`` (the paper's OpenAI-Baselines PPO): u ~ N(μ(s), diag(σ)²) with a
    state-independent log σ, and the environment receives a = clip(u, −1, 1).
``tanh_gaussian`` (Brax's PPO): u ~ N(μ(s), diag(σ(s))²) with σ(s) = softplus(ρ(s)) + 0.001
    from the policy network, and the environment receives a = tanh(u).

Either way the rollout stores u, so the PPO ratio π_θ(u)/π_θold(u) is exact: tanh's Jacobian
depends on u alone and cancels. The entropy bonus is the entropy of the action the env
sees: H[N(μ, σ)] for ``gaussian``; for ``tanh_gaussian`` H[a] = H[u] + E[Σ log(1 − tanh² u)],
estimated, as Brax does, with one reparameterized draw u = μ + σ ε, which penalizes
saturated actions.
"""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp

POLICIES = ("gaussian", "tanh_gaussian")
MIN_STD = 1e-3  # tanh_gaussian's floor on σ(s), as Brax's NormalTanhDistribution


def distribution(loc: jax.Array, log_std: jax.Array) -> distrax.Distribution:
    """N(loc, diag(exp(log_std))²) over the pre-squash action u."""
    return distrax.MultivariateNormalDiag(loc, jnp.exp(log_std) * jnp.ones_like(loc))


def env_action(kind: str, u: jax.Array) -> jax.Array:
    """The action the environment receives, in [−1, 1]."""
    return jnp.tanh(u) if kind == "tanh_gaussian" else jnp.clip(u, -1.0, 1.0)


def log_std_from_raw(raw: jax.Array) -> jax.Array:
    """tanh_gaussian's state-dependent scale: log(softplus(ρ) + 0.001)."""
    return jnp.log(jax.nn.softplus(raw) + MIN_STD)


def _log_one_minus_tanh_squared(u: jax.Array) -> jax.Array:
    """log(1 − tanh² u) = 2 (log 2 − u − softplus(−2u)), stable for large |u|."""
    return 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def entropy(kind: str, loc: jax.Array, log_std: jax.Array, key: jax.Array) -> jax.Array:
    """Entropy of the env's action per sample ([...] for loc [..., A])."""
    gaussian = distribution(loc, log_std).entropy()
    if kind != "tanh_gaussian":
        return gaussian
    u = loc + jnp.exp(log_std) * jax.random.normal(key, loc.shape, loc.dtype)
    return gaussian + jnp.sum(_log_one_minus_tanh_squared(u), axis=-1)
