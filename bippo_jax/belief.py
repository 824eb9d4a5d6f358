"""The Gaussian belief filter with dense missing masks (paper Eqs. b̃_t, b_t, F_t; App. A.2).

Belief b_t = N(μ_t, Σ_t). With the sub-permutation matrix H_t that keeps the observed
components, the update is

    F_t = Σ̃_t Hᵀ [H (Σ̃_t + Σε) Hᵀ]⁻¹ H,   μ_t = μ̃_t + F_t (x_t − μ̃_t),   Σ_t = Σ̃_t − F_t Σ̃_t.

H changes size with the number of observed components, so it never appears here. With
M = diag(w) the dense equivalent keeps every shape at D:

    S = M (Σ̃ + Σε) M + (I − M)      (block-diagonal: the observed block, and I elsewhere)
    [H (Σ̃ + Σε) Hᵀ]⁻¹  ↔  M S⁻¹ M,   so  F = Σ̃ M S⁻¹ M.

S is solved through its Cholesky factor L (never ``inv``). By default (``form="whitened"``,
``condition``) one triangular solve with D + 1 right-hand sides gives W = L⁻¹ M Σ̃ and
z = L⁻¹ M (x − μ̃); since S⁻¹ = L⁻ᵀ L⁻¹,

    μ = μ̃ + Wᵀ z,   Σ = Σ̃ − Wᵀ W   (= Σ̃ − F Σ̃),   log p = −½ (zᵀ z + log det S + n log 2π),

one factorization, one solve and one D×D product a step. ``form="joseph"``
(``condition_joseph``) forms F explicitly and the covariance in Joseph form,
Σ = (I − F) Σ̃ (I − F)ᵀ + F Σε Fᵀ, which is first-order insensitive to errors in F, at the
price of two more solves and three more products. A relative jitter of ~10 ulp of the
observed block's scale is added to the observed diagonal only, so missing dimensions stay
exactly untouched (in the whitened form it enters Σ as that much extra noise; in the
Joseph form only F).

With a diagonal Σε = diag(σ²) the same update can be made one component at a time
(``form="sequential"``, ``condition_sequential``): for i = 1..D, if w_i = 1,

    s_i = Σ_ii + σ_i²,   μ ← μ + Σ_{:,i} (x_i − μ_i) / s_i,   Σ ← Σ − Σ_{:,i} Σ_{i,:} / s_i,
    log p += log N(x_i | μ_i, s_i),

with μ, Σ the running belief. Observations whose noises are independent can be absorbed
in any order, so this equals the matrix update, and by the chain rule the summed scalar
log densities equal the joint one. It needs no Cholesky factor and no triangular solve:
D rank-one updates, each an outer product (the same O(D³) work in a chain of D steps).

Every function works on one belief and one observation; ``lax.scan`` lifts the filter over
time and ``vmap`` over environments. The filter knows nothing of networks: the predict
step is a function passed in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve, solve_triangular


class Belief(NamedTuple):
    """A Gaussian belief N(mean, cov); mean [D], cov [D, D]."""

    mean: jax.Array
    cov: jax.Array


PredictFn = Callable[[Belief, jax.Array], Belief]  # (b_t, a_t) -> b̃_{t+1}


def symmetrize(matrix: jax.Array) -> jax.Array:
    return 0.5 * (matrix + matrix.T)


def precise_matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b with float32 inputs kept whole: every product of the filter goes through here.

    On GPUs with tensor cores XLA's default float32 dot rounds its inputs to TF32 (a 10-bit
    mantissa, ~5e-4 relative). The update's Σ̃ − WᵀW cancels: an observed component's
    posterior variance is ~σ_ε² where the prior's is Σ̃_ii, and with small noise (σ = 0.1,
    a ratio ~1e-4) TF32's error in WᵀW exceeds the posterior. Σ_t then went indefinite and
    every belief log-likelihood NaN on an H100 (2026-12-16, the Hopper sweep).
    """
    return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def update_jitter(observed_diag: jax.Array, m: jax.Array) -> jax.Array:
    """The update's jitter: 10 ulp of the observed block's mean variance, plus √tiny.

    ``observed_diag`` is diag(M (Σ̃ + Σε) M), ``m`` the float mask. With Σε = 0 this is the
    update's only noise: along an eigenvector of Σ̃ with eigenvalue λ the posterior keeps
    out jitter / (λ + jitter) of the innovation.
    """
    scale = jnp.sum(observed_diag) / jnp.maximum(jnp.sum(m), 1.0)
    return 10.0 * jnp.finfo(observed_diag.dtype).eps * scale + jnp.sqrt(jnp.finfo(observed_diag.dtype).tiny)


def _observed_system(cov: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """S = M cov M + (I − M) + jitter·M, and the float mask m (1 = observed)."""
    m = mask.astype(cov.dtype)
    observed = cov * (m[:, None] * m[None, :])
    jitter = update_jitter(jnp.diagonal(observed), m)
    system = observed + jnp.diag((1.0 - m) + jitter * m)
    return system, m


def _log_density(chol: jax.Array, residual: jax.Array, m: jax.Array) -> jax.Array:
    """−½ (rᵀ S⁻¹ r + log det S + n log 2π) over the observed block, S = L Lᵀ."""
    return _log_density_whitened(chol, solve_triangular(chol, residual, lower=True), m)


def _log_density_whitened(chol: jax.Array, whitened: jax.Array, m: jax.Array) -> jax.Array:
    """``_log_density`` given z = L⁻¹ r: −½ (zᵀ z + log det S + n log 2π)."""
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)) * m)
    return -0.5 * (precise_matmul(whitened, whitened) + log_det + jnp.sum(m) * jnp.log(2.0 * jnp.pi))


def condition(mean, cov, obs, mask, noise_cov):
    """``kalman_update`` and ``masked_log_likelihood(obs, mask, mean, cov + noise_cov)`` at once.

    Returns (μ, Σ, log N(H x | H μ̃, H (Σ̃ + Σε) Hᵀ)), sharing one Cholesky factor of S.
    """
    with jax.named_scope("kalman_update"):  # names the ops for profiles (benchmarks/profile_trainer.py)
        return _condition(mean, cov, obs, mask, noise_cov)


def _condition(mean, cov, obs, mask, noise_cov):
    system, m = _observed_system(cov + noise_cov, mask)
    chol = jnp.linalg.cholesky(system)
    innovation = m * (obs - mean)
    # One triangular solve gives W = L⁻¹ M Σ̃ and z = L⁻¹ M (x − μ̃) together; then
    # F (x − μ̃) = Wᵀ z and F Σ̃ = Σ̃ M L⁻ᵀ L⁻¹ M Σ̃ = Wᵀ W.
    solved = solve_triangular(chol, jnp.concatenate([m[:, None] * cov, innovation[:, None]], axis=1), lower=True)
    whitened_cov, whitened = solved[:, :-1], solved[:, -1]
    new_mean = mean + precise_matmul(whitened_cov.T, whitened)
    new_cov = symmetrize(cov - precise_matmul(whitened_cov.T, whitened_cov))
    return new_mean, new_cov, _log_density_whitened(chol, whitened, m)


def condition_joseph(mean, cov, obs, mask, noise_cov):
    """``condition`` with the gain formed explicitly and the covariance in Joseph form,
    Σ = (I − F) Σ̃ (I − F)ᵀ + F Σε Fᵀ: first-order insensitive to errors in F (here the
    jitter's), at the cost of a Cholesky solve with D right-hand sides, another triangular
    solve for the likelihood and four D×D products. ``kalman_update=joseph``."""
    with jax.named_scope("kalman_update"):
        system, m = _observed_system(cov + noise_cov, mask)
        chol = jnp.linalg.cholesky(system)
        innovation = m * (obs - mean)
        # F = Σ̃ M S⁻¹ M; S⁻¹ M Σ̃ is one Cholesky solve with D right-hand sides.
        gain = (m[:, None] * cho_solve((chol, True), m[:, None] * cov)).T
        new_mean = mean + precise_matmul(gain, innovation)
        residual = jnp.eye(mean.shape[-1], dtype=cov.dtype) - gain
        new_cov = symmetrize(
            precise_matmul(precise_matmul(residual, cov), residual.T)
            + precise_matmul(precise_matmul(gain, noise_cov), gain.T)
        )
        return new_mean, new_cov, _log_density(chol, innovation, m)


KALMAN_FORMS = ("whitened", "joseph", "sequential")


def condition_sequential(mean, cov, obs, mask, noise_var, unroll: int | bool = 1):
    """``condition`` for Σε = diag(noise_var), one observed component at a time.

    Returns the same (μ, Σ, log N(H x | H μ̃, H (Σ̃ + Σε) Hᵀ)) as ``condition(mean, cov,
    obs, mask, jnp.diag(noise_var))`` (see the module doc), from D scalar updates under
    ``lax.scan``: no Cholesky factor, no triangular solve, no matrix inverse. Each s_i is
    floored at the matrix forms' jitter (~10 ulp of the observed block's scale), which only
    a degenerate s_i (no noise, a component already determined by earlier ones) reaches; a
    missing component changes nothing (its step is multiplied by w_i = 0 and its s_i
    replaced by 1, so neither value nor gradient can see it). ``unroll`` is the scan's over
    the D components (``True``: a straight-line program, no loop).
    """
    m = mask.astype(cov.dtype)
    floor = update_jitter(m * (jnp.diagonal(cov) + noise_var), m)

    def absorb(carry, component):
        mean, cov, log_lik = carry
        index, x, var, w = component
        column = jax.lax.dynamic_index_in_dim(cov, index, axis=1, keepdims=False)
        variance = jax.lax.dynamic_index_in_dim(column, index, keepdims=False)
        # Σ_ii can round to 0 or below once correlated components were absorbed.
        s = jnp.where(w > 0, jnp.maximum(variance + var, floor), 1.0)
        residual = w * (x - jax.lax.dynamic_index_in_dim(mean, index, keepdims=False))
        # c cᵀ with c = Σ_{:,i} √(w/s) is symmetric to the last bit, unlike k Σ_{i,:};
        # w ∈ {0, 1}, so √(w/s) = w/√s, whose gradient stays finite at w = 0.
        scaled = column * (w * jax.lax.rsqrt(s))
        mean = mean + column * (w * residual / s)
        cov = cov - scaled[:, None] * scaled[None, :]
        log_lik = log_lik - 0.5 * w * (residual * residual / s + jnp.log(s) + jnp.log(2.0 * jnp.pi))
        return (mean, cov, log_lik), None

    components = (jnp.arange(mean.shape[-1]), obs, noise_var, m)
    zero = jnp.zeros((), cov.dtype)
    with jax.named_scope("kalman_update"):
        (new_mean, new_cov, log_lik), _ = jax.lax.scan(absorb, (mean, cov, zero), components, unroll=unroll)
    return new_mean, new_cov, log_lik


def condition_in_form(form: str, mean, cov, obs, mask, noise_cov):
    """``condition`` (``form="whitened"``), ``condition_joseph`` (``"joseph"``) or
    ``condition_sequential`` (``"sequential"``, which reads only the diagonal of
    ``noise_cov``: use it for independent noise)."""
    if form == "whitened":
        return condition(mean, cov, obs, mask, noise_cov)
    if form == "joseph":
        return condition_joseph(mean, cov, obs, mask, noise_cov)
    if form == "sequential":
        return condition_sequential(mean, cov, obs, mask, jnp.diagonal(noise_cov))
    raise ValueError(f"unknown Kalman update form {form!r}; allowed: {', '.join(KALMAN_FORMS)}")


def kalman_update(
    mean: jax.Array, cov: jax.Array, obs: jax.Array, mask: jax.Array, noise_cov: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Conditions N(mean, cov) on the observed part of ``obs``.

    Args:
      mean: μ̃ [D]; cov: Σ̃ [D, D] (the intermediate belief).
      obs: x [D], any value in missing slots (ignored).
      mask: w [D], 1/True = observed.
      noise_cov: Σε [D, D].
    Returns:
      (μ, Σ) with μ = μ̃ + F (x − μ̃), Σ = Σ̃ − F Σ̃, F = Σ̃ Hᵀ [H (Σ̃ + Σε) Hᵀ]⁻¹ H.
      Nothing missing and Σε = 0 gives μ = x, Σ = 0; everything missing gives μ̃, Σ̃.
    """
    new_mean, new_cov, _ = condition(mean, cov, obs, mask, noise_cov)
    return new_mean, new_cov


def masked_log_likelihood(obs: jax.Array, mask: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """log N(H x | H mean, H cov Hᵀ): the density of the observed part only.

    ``cov`` already includes the observation noise. Missing dimensions contribute exactly
    nothing (their block of S is the identity with a zero residual); with nothing observed
    the result is 0.
    """
    system, m = _observed_system(cov, mask)
    return _log_density(jnp.linalg.cholesky(system), m * (obs - mean), m)


def filter_step(
    predict_fn: PredictFn,
    initial: Belief,
    previous: Belief,
    obs: jax.Array,
    mask: jax.Array,
    prev_action: jax.Array,
    is_first: jax.Array,
    noise_cov: jax.Array,
    form: str = "whitened",
) -> tuple[Belief, Belief, jax.Array]:
    """One filter step: predict b̃_t from b_{t−1}, score x_t, update to b_t.

    b̃_t = predict_fn(b_{t−1}, a_{t−1}) — for BI-PPO N(f^μ(μ_{t−1}, a_{t−1}),
    f^Σ(μ_{t−1}, a_{t−1})); for a linear-Gaussian system N(A μ + B a, A Σ Aᵀ + Q) —
    or the initial belief b̃_1 at an episode's first step (``is_first``). Returns (b_t, b̃_t, log p(H x_t | b̃_t, Σε)).
    ``form`` picks the update's formulation (``KALMAN_FORMS``; ``sequential`` needs a diagonal Σε).
    """
    prior = predict_prior(predict_fn, initial, previous, prev_action, is_first)
    # kalman_update and masked_log_likelihood(x, w, μ̃, Σ̃ + Σε) share S: factor it once.
    new_mean, new_cov, log_lik = condition_in_form(form, prior.mean, prior.cov, obs, mask, noise_cov)
    return Belief(new_mean, new_cov), prior, log_lik


def is_finite(belief: Belief) -> jax.Array:
    """[] bool: every entry of the mean and the covariance is finite."""
    return jnp.all(jnp.isfinite(belief.mean)) & jnp.all(jnp.isfinite(belief.cov))


def finite_or(belief: Belief, fallback: Belief) -> tuple[Belief, jax.Array]:
    """``belief`` where it is finite, else ``fallback``; and a [] float flag, 1.0 where it fell back.

    A float32 update can fail where exact arithmetic would not (a Cholesky factor of an S
    whose conditioning float32 cannot hold comes out NaN, e.g. with Σε = 0 and an
    ill-conditioned Σ̃), and a NaN belief would reach the policy, its actions and the
    simulator, whose solver then runs to its iteration caps: under ``vmap`` every run of a
    program waits for that one. BI-PPO keeps b̃_t in place of such a b_t (the step's
    observation left out) and b̃_1 where b̃_t is non-finite too (``methods.bi``)."""
    ok = is_finite(belief)
    kept = jax.tree.map(lambda a, b: jnp.where(ok, a, b), belief, fallback)
    return kept, 1.0 - ok.astype(belief.mean.dtype)


def predict_prior(
    predict_fn: PredictFn, initial: Belief, previous: Belief, prev_action: jax.Array, is_first: jax.Array
) -> Belief:
    """b̃_t: predict_fn(b_{t−1}, a_{t−1}), or the initial belief b̃_1 where ``is_first``."""
    predicted = predict_fn(previous, prev_action)
    return jax.tree.map(lambda a, b: jnp.where(is_first, a, b), initial, predicted)


def log_likelihood_in_form(form: str, obs, mask, mean, cov, noise_cov) -> jax.Array:
    """log N(H x | H μ̃, H (Σ̃ + Σε) Hᵀ) alone, as ``condition_in_form(form, ...)`` computes it:
    one Cholesky factor and one triangular solve of a vector for the matrix forms; the D
    scalar updates for ``sequential`` (so that that form stays free of factorizations)."""
    if form == "sequential":
        return condition_sequential(mean, cov, obs, mask, jnp.diagonal(noise_cov))[2]
    if form not in KALMAN_FORMS:
        raise ValueError(f"unknown Kalman update form {form!r}; allowed: {', '.join(KALMAN_FORMS)}")
    with jax.named_scope("kalman_update"):
        return masked_log_likelihood(obs, mask, mean, cov + noise_cov)


def filter_sequence(
    predict_fn: PredictFn,
    initial: Belief,
    start: Belief,
    obs: jax.Array,
    mask: jax.Array,
    prev_actions: jax.Array,
    is_first: jax.Array,
    noise_cov: jax.Array,
    form: str = "whitened",
) -> tuple[Belief, tuple[Belief, Belief, jax.Array]]:
    """Runs ``filter_step`` over a sequence with ``lax.scan``.

    Args are time-major: obs, mask [T, D]; prev_actions [T, A] (a_{t−1}, any value at an
    episode start); is_first [T]. ``start`` is the belief before the first step (ignored
    if is_first[0]). Returns the last belief and (posteriors, priors, log-likelihoods)
    stacked over T.
    """

    def step(belief, inputs):
        x, w, a, first = inputs
        posterior, prior, log_lik = filter_step(predict_fn, initial, belief, x, w, a, first, noise_cov, form)
        return posterior, (posterior, prior, log_lik)

    return jax.lax.scan(step, start, (obs, mask, prev_actions, is_first))
