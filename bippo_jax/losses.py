"""Pure loss functions: GAE, the PPO clipped surrogate, the value loss, the joint objective.

Each returns plain arrays; hyperparameters are arguments (bind them with functools.partial).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from bippo_jax.config import ADVANTAGE_ESTIMATORS


def gae(
    rewards: jax.Array,
    values: jax.Array,
    bootstrap_value: jax.Array,
    terminations: jax.Array,
    truncations: jax.Array,
    gamma: float,
    gae_lambda: float,
    window: int | None = None,
    estimator: str = "gae",
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation over a time-major segment ([T, ...]).

    δ_t = r_t + γ (1 − term_t) V_{t+1} − V_t and Â_t = δ_t + γλ (1 − done_t) Â_{t+1}.
    A truncated step (time limit) has no valid successor value in an auto-resetting env,
    so, as in Brax, its δ is zeroed and the recursion restarts there.
    ``window`` (dividing T) also restarts the recursion after every ``window`` steps: the
    last step of each window keeps its δ, bootstrapped from V_{t+1}, so Â_t sums δ only up
    to the end of t's window. This is how Brax's PPO computes advantages, within each
    unroll (5 steps on Ant), which leans on V more than one long segment. None = T.

    ``estimator="brax"`` keeps the value targets v_t = Â_t + V_t but gives the policy Brax's
    PPO advantage, r_t + γ (1 − term_t) v_{t+1} − V_t (zero where truncated; v_{t+1} = V_{t+1}
    at a window's or the segment's end), which is δ_t + γ (1 − done_t) Â_{t+1}: GAE whose
    first link has weight γ, not γλ (equal to GAE at λ = 1).
    Returns (advantages, value targets Â + V).
    """
    if estimator not in ADVANTAGE_ESTIMATORS:
        raise ValueError(f"unknown advantage estimator {estimator!r}; allowed: {', '.join(ADVANTAGE_ESTIMATORS)}")
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    not_truncated = 1.0 - truncations
    not_terminated = 1.0 - terminations
    deltas = (rewards + gamma * not_terminated * next_values - values) * not_truncated
    links = gamma * not_terminated * not_truncated  # γ (1 − done_t): how far Â_{t+1} reaches back
    if window is not None:
        steps = jnp.arange(rewards.shape[0]).reshape((-1,) + (1,) * (rewards.ndim - 1))
        links = links * (steps % window != window - 1)
    continues = gae_lambda * links

    def backward(acc, inputs):
        delta, cont = inputs
        acc = delta + cont * acc
        return acc, acc

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(bootstrap_value), (deltas, continues), reverse=True)
    targets = advantages + values
    if estimator == "brax":
        following = jnp.concatenate([advantages[1:], jnp.zeros_like(bootstrap_value)[None]], axis=0)
        return deltas + links * following, targets
    return advantages, targets


def normalize_advantages(advantages: jax.Array) -> jax.Array:
    return (advantages - advantages.mean()) / (advantages.std() + 1e-8)


def clipped_surrogate(log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array, clip_eps: float):
    """L^policy = E[min(ρ Â, clip(ρ, 1 − ε, 1 + ε) Â)], ρ = π_θ(a|·) / π_θold(a|·).

    Returns (L^policy, approximate KL E[ρ − 1 − log ρ], fraction of clipped ratios).
    """
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages)
    approx_kl = jnp.mean(ratio - 1.0 - log_ratio)
    clip_fraction = jnp.mean(jnp.abs(ratio - 1.0) > clip_eps)
    return surrogate.mean(), approx_kl, clip_fraction


def value_loss(values: jax.Array, targets: jax.Array) -> jax.Array:
    """L^value = ½ E[(V − V_target)²]."""
    return 0.5 * jnp.mean((values - targets) ** 2)


def actor_critic_objective(
    policy_objective: jax.Array, value_term: jax.Array, entropy: jax.Array, value_coef: float, entropy_coef: float
) -> jax.Array:
    """The actor-critic's part of J: −L^policy + λv L^value − c_H H[π]."""
    return -policy_objective + value_coef * value_term - entropy_coef * entropy


def clip_each_by_global_norm(gradients, max_norm: float):
    """Σ_k g_k · min(1, c / ‖g_k‖): each term's gradient clipped to global norm c on its own.

    J's parts live on different scales: the model's log-likelihood sharpens without bound as
    the noise Σε → 0 (σ = 0, nothing missing), and its gradient grows with it. Clipping their
    sum would let that gradient take the whole norm budget and all but stop the policy's
    learning (BI-PPO reached 539 instead of 1000 on clean inverted_pendulum; 2026-12-15).
    """
    clipped = []
    for g in gradients:
        norm = optax.global_norm(g)
        scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
        clipped.append(jax.tree.map(lambda x, scale=scale: x * scale, g))
    return jax.tree.map(lambda *xs: sum(xs), *clipped)


def joint_objective(
    policy_objective: jax.Array,
    value_term: jax.Array,
    model_log_lik: jax.Array,
    entropy: jax.Array,
    value_coef: float,
    model_coef: float,
    entropy_coef: float,
) -> jax.Array:
    """J = −L^policy + λv L^value − λp L̂^model − c_H H[π] (minimized)."""
    actor_critic = actor_critic_objective(policy_objective, value_term, entropy, value_coef, entropy_coef)
    return actor_critic - model_coef * model_log_lik
