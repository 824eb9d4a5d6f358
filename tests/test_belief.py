"""The belief filter against independent float64 references.

References: a textbook Kalman filter that builds the paper's sub-permutation matrix H_t
explicitly (numpy, float64), scipy's multivariate normal density, and TFP's
LinearGaussianStateSpaceModel for whole-step masks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from bippo_jax import config
from bippo_jax.belief import (
    KALMAN_FORMS,
    Belief,
    condition_in_form,
    condition_sequential,
    filter_sequence,
    kalman_update,
    masked_log_likelihood,
)
from tests.jaxprs import equations

D = 5


def sub_permutation(mask: np.ndarray) -> np.ndarray:
    """H_t ∈ R^{(D−M_t)×D}: H[j, I_o[j]] = 1 (the paper's construction)."""
    observed = np.flatnonzero(mask)
    H = np.zeros((len(observed), len(mask)))
    H[np.arange(len(observed)), observed] = 1.0
    return H


def textbook_update(mean, cov, obs, mask, noise_cov):
    """F = Σ̃ Hᵀ [H (Σ̃ + Σε) Hᵀ]⁻¹ H; μ = μ̃ + F (x − μ̃); Σ = Σ̃ − F Σ̃ (explicit inverse, float64)."""
    H = sub_permutation(mask)
    if H.shape[0] == 0:
        return mean.copy(), cov.copy()
    F = cov @ H.T @ np.linalg.inv(H @ (cov + noise_cov) @ H.T) @ H
    return mean + F @ (obs - mean), cov - F @ cov


def textbook_log_likelihood(obs, mask, mean, cov):
    H = sub_permutation(mask)
    if H.shape[0] == 0:
        return 0.0
    return stats.multivariate_normal(H @ mean, H @ cov @ H.T).logpdf(H @ obs)


def random_spd(rng, dim, scale=1.0):
    a = rng.normal(size=(dim, dim))
    return scale * (a @ a.T / dim + 0.1 * np.eye(dim))


def random_case(rng, mask):
    mean = rng.normal(size=D)
    cov = random_spd(rng, D)
    noise_cov = np.diag(rng.uniform(0.01, 0.2, size=D))
    obs = rng.normal(size=D) * mask  # zeros in missing slots, as the corruption makes them
    return mean, cov, obs, mask.astype(bool), noise_cov


MASKS = {
    "none_missing": np.ones(D),
    "some_missing": np.array([1, 0, 1, 1, 0]),
    "one_observed": np.array([0, 0, 0, 1, 0]),
    "all_missing": np.zeros(D),
}


@pytest.mark.parametrize("mask_name", list(MASKS))
@pytest.mark.parametrize("trial", range(3))
def test_kalman_update_matches_textbook_float64(mask_name, trial):
    rng = np.random.default_rng(100 * trial + len(mask_name))
    mean, cov, obs, mask, noise_cov = random_case(rng, MASKS[mask_name])
    want_mean, want_cov = textbook_update(mean, cov, obs, mask, noise_cov)
    with jax.enable_x64(True):
        got_mean, got_cov = kalman_update(*map(jnp.asarray, (mean, cov, obs, mask, noise_cov)))
        assert got_mean.dtype == jnp.float64
    np.testing.assert_allclose(got_mean, want_mean, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(got_cov, want_cov, rtol=1e-9, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(got_cov), np.asarray(got_cov).T)


@pytest.mark.parametrize("form", KALMAN_FORMS)
@pytest.mark.parametrize("mask_name", list(MASKS))
def test_every_form_matches_textbook_float64(form, mask_name):
    """(μ, Σ, log p) of each formulation against the explicit-H filter and scipy's density."""
    rng = np.random.default_rng(17 + len(mask_name))
    mean, cov, obs, mask, noise_cov = random_case(rng, MASKS[mask_name])
    want_mean, want_cov = textbook_update(mean, cov, obs, mask, noise_cov)
    want_ll = textbook_log_likelihood(obs, mask, mean, cov + noise_cov)
    with jax.enable_x64(True):
        got_mean, got_cov, got_ll = condition_in_form(form, *map(jnp.asarray, (mean, cov, obs, mask, noise_cov)))
    np.testing.assert_allclose(got_mean, want_mean, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(got_cov, want_cov, rtol=1e-9, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(got_cov), np.asarray(got_cov).T)
    np.testing.assert_allclose(float(got_ll), want_ll, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("mask_name", list(MASKS))
def test_masked_log_likelihood_matches_textbook_float64(mask_name):
    rng = np.random.default_rng(7 + len(mask_name))
    mean, cov, obs, mask, noise_cov = random_case(rng, MASKS[mask_name])
    want = textbook_log_likelihood(obs, mask, mean, cov + noise_cov)
    with jax.enable_x64(True):
        got = masked_log_likelihood(*map(jnp.asarray, (obs, mask, mean, cov + noise_cov)))
    np.testing.assert_allclose(float(got), want, rtol=1e-10, atol=1e-10)


def test_missing_dimensions_contribute_nothing():
    """Changing a missing slot's obs, mean or covariance entries leaves both outputs unchanged."""
    rng = np.random.default_rng(3)
    mean, cov, obs, mask, noise_cov = random_case(rng, MASKS["some_missing"])
    ll = masked_log_likelihood(obs, mask, mean, cov + noise_cov)
    obs2, mean2, cov2 = obs.copy(), mean.copy(), cov.copy()
    obs2[1] = 123.0
    mean2[4] = -50.0
    cov2[1, 1] = 40.0  # still positive definite
    ll2 = masked_log_likelihood(obs2, mask, mean2, cov2 + noise_cov)
    assert float(ll) == float(ll2)
    assert float(masked_log_likelihood(obs, np.zeros(D, bool), mean, cov)) == 0.0


@pytest.mark.parametrize("form", KALMAN_FORMS)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_limit_nothing_missing_no_noise_collapses_to_observation(dtype, form):
    rng = np.random.default_rng(11)
    mean, cov, obs, mask, _ = random_case(rng, MASKS["none_missing"])
    with jax.enable_x64(dtype == jnp.float64):
        args = [jnp.asarray(a, dtype) for a in (mean, cov, obs)]
        new_mean, new_cov, _ = condition_in_form(form, *args[:3], jnp.asarray(mask), jnp.zeros((D, D), dtype))
    tol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(new_mean, obs, atol=tol)
    np.testing.assert_allclose(new_cov, np.zeros((D, D)), atol=tol)


@pytest.mark.parametrize("form", KALMAN_FORMS)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_limit_everything_missing_keeps_prior_exactly(dtype, form):
    rng = np.random.default_rng(12)
    mean, cov, obs, _, noise_cov = random_case(rng, MASKS["all_missing"])
    obs = rng.normal(size=D)  # even non-zero values in missing slots are ignored
    with jax.enable_x64(dtype == jnp.float64):
        args = [jnp.asarray(a, dtype) for a in (mean, cov, obs)]
        new_mean, new_cov, _ = condition_in_form(form, *args, jnp.zeros(D, bool), jnp.asarray(noise_cov, dtype))
    np.testing.assert_array_equal(new_mean, np.asarray(args[0]))
    np.testing.assert_allclose(new_cov, np.asarray(args[1]), rtol=1e-6 if dtype == jnp.float32 else 1e-15)


@pytest.mark.parametrize("form", KALMAN_FORMS)
def test_no_nan_with_large_scale_differences_float32(form):
    """Observed block with variances from 1e-6 to 1e2: still finite, symmetric, PSD."""
    scales = np.array([1e-3, 1e-2, 1.0, 10.0, 1e-3])
    cov = np.diag(scales**2)
    noise = np.diag(np.full(D, 1e-8))
    mean, obs = np.zeros(D), np.ones(D)
    new_mean, new_cov, _ = condition_in_form(
        form,
        jnp.asarray(mean, jnp.float32),
        jnp.asarray(cov, jnp.float32),
        jnp.asarray(obs, jnp.float32),
        jnp.array([1, 1, 0, 1, 1], bool),
        jnp.asarray(noise, jnp.float32),
    )
    assert np.all(np.isfinite(new_mean)) and np.all(np.isfinite(new_cov))
    assert np.min(np.linalg.eigvalsh(np.asarray(new_cov, np.float64))) > -1e-6


def dot_products(fn, *args) -> list[tuple]:
    """(precision, output shape) of every dot_general in ``fn``'s jaxpr, nested ones included."""
    return [
        (eqn.params["precision"], eqn.outvars[0].aval.shape)
        for eqn in equations(jax.make_jaxpr(fn)(*args).jaxpr)
        if eqn.primitive.name == "dot_general"
    ]


HIGHEST = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)


@pytest.mark.parametrize("form", KALMAN_FORMS)
def test_every_product_of_the_filter_asks_for_full_float32_precision(form):
    """On a GPU a dot of default precision rounds float32 inputs to TF32, which made the
    posterior Σ indefinite (Σ̃ − WᵀW cancels); this runs on the CPU, where the rounding
    does not happen, so the request itself is what is checked."""
    rng = np.random.default_rng(0)
    mean, cov, obs, mask, noise_cov = random_case(rng, MASKS["some_missing"])
    args = [jnp.asarray(x, jnp.float32) for x in (mean, cov, obs)] + [jnp.asarray(mask, bool)]
    noise = jnp.asarray(noise_cov, jnp.float32)
    products = dot_products(lambda *a: condition_in_form(form, *a), *args, noise)
    products += dot_products(masked_log_likelihood, args[2], args[3], args[0], args[1])
    assert products and all(p == HIGHEST for p, _ in products), products


def test_bi_forms_its_covariances_at_full_float32_precision():
    """Σ̃ = L Lᵀ and the update's products in a whole BI step ask for HIGHEST precision
    (every D×D product; the networks' own layers may round)."""
    from bippo_jax.config import make_config
    from bippo_jax.methods import StepInput
    from bippo_jax.train import make_agent

    agent = make_agent(make_config({"method": "bi"}), D, 2)
    params = agent.init(jax.random.PRNGKey(0))
    inp = StepInput(
        obs=jnp.ones(D),
        mask=jnp.asarray(MASKS["some_missing"], bool),
        clean_obs=jnp.zeros(D),
        prev_action=jnp.zeros(2),
        is_first=jnp.asarray(False),
    )
    step = lambda p, s: agent.step(p, s, inp, jnp.full(D, 1e-4))  # noqa: E731
    square = [p for p, shape in dot_products(step, params, agent.initial_state(params)) if shape == (D, D)]
    assert len(square) >= 2 and all(p == HIGHEST for p in square), square


# ---- the sequential form: D scalar updates, Σε diagonal ----------------------------------


def test_config_lists_the_filter_forms():
    assert config.KALMAN_UPDATE == KALMAN_FORMS


@pytest.mark.parametrize("form", ["joseph", "sequential"])
@pytest.mark.parametrize("mask_name", list(MASKS))
def test_every_form_has_the_same_gradients(form, mask_name):
    """Through Σ̃ = G Gᵀ (as BI builds it) and μ̃, a loss on (μ, Σ, log p) has the default
    (whitened) form's gradient."""
    rng = np.random.default_rng(31 + len(mask_name))
    mean, cov, obs, mask, noise_cov = random_case(rng, MASKS[mask_name])
    chol = np.linalg.cholesky(cov)
    weights = rng.normal(size=(D, D))

    def loss(form):
        def fn(mean, chol):
            new_mean, new_cov, ll = condition_in_form(form, mean, chol @ chol.T, obs, mask, noise_cov)
            return ll + jnp.sum(new_mean**3) + jnp.sum(weights * new_cov)

        return fn

    with jax.enable_x64(True):
        args = (jnp.asarray(mean), jnp.asarray(chol))
        want = jax.grad(loss("whitened"), argnums=(0, 1))(*args)
        got = jax.grad(loss(form), argnums=(0, 1))(*args)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-10)


def test_sequential_update_float32_extremes_stay_finite():
    """No noise on a collapsing block, all missing, large scale differences: finite values and gradients."""
    scales = np.array([1e-3, 1e-2, 1.0, 10.0, 1e-3])
    cov = jnp.asarray(np.diag(scales**2) + 1e-7, jnp.float32)
    obs = jnp.ones(D, jnp.float32)
    for mask in ([1, 1, 0, 1, 1], [1] * D, [0] * D):
        mask = jnp.array(mask, bool)
        new_mean, new_cov, ll = condition_sequential(jnp.zeros(D), cov, obs, mask, jnp.full(D, 1e-8))
        assert np.all(np.isfinite(new_mean)) and np.all(np.isfinite(new_cov)) and np.isfinite(float(ll))
        assert np.min(np.linalg.eigvalsh(np.asarray(new_cov, np.float64))) > -1e-6
        grads = jax.grad(lambda c, m=mask: condition_sequential(jnp.zeros(D), c, obs, m, jnp.full(D, 1e-2))[2])(cov)
        assert np.all(np.isfinite(grads))


# ---- the probe system: a linear-Gaussian SSM where the Kalman filter is exact ----------


def linear_system(rng, dim=4, action_dim=2):
    A = np.linalg.qr(rng.normal(size=(dim, dim)))[0] * 0.95
    B = rng.normal(size=(dim, action_dim)) * 0.3
    Q = random_spd(rng, dim, 0.05)
    R = np.diag(rng.uniform(0.01, 0.1, size=dim))
    return A, B, Q, R


def simulate(rng, A, B, Q, R, m0, P0, T, p_missing):
    dim = A.shape[0]
    s = rng.multivariate_normal(m0, P0)
    xs, ws, acts, firsts = [], [], [], []
    prev_a = np.zeros(B.shape[1])
    for t in range(T):
        first = t == 0 or t == T // 2  # an episode boundary in the middle
        if first:
            s = rng.multivariate_normal(m0, P0)
            prev_a = np.zeros(B.shape[1])
        w = rng.uniform(size=dim) >= p_missing
        x = np.where(w, s + rng.multivariate_normal(np.zeros(dim), R), 0.0)
        xs.append(x), ws.append(w), acts.append(prev_a), firsts.append(first)
        a = rng.normal(size=B.shape[1])
        s = A @ s + B @ a + rng.multivariate_normal(np.zeros(dim), Q)
        prev_a = a
    return np.array(xs), np.array(ws), np.array(acts), np.array(firsts)


def textbook_filter(A, B, Q, R, m0, P0, xs, ws, acts, firsts):
    means, covs, lls = [], [], []
    mean, cov = m0, P0
    for x, w, a, first in zip(xs, ws, acts, firsts, strict=False):
        if first:
            prior_mean, prior_cov = m0, P0
        else:
            prior_mean, prior_cov = A @ mean + B @ a, A @ cov @ A.T + Q
        lls.append(textbook_log_likelihood(x, w, prior_mean, prior_cov + R))
        mean, cov = textbook_update(prior_mean, prior_cov, x, w, R)
        means.append(mean), covs.append(cov)
    return np.array(means), np.array(covs), np.array(lls)


@pytest.mark.parametrize("form", KALMAN_FORMS)
def test_filter_sequence_equals_exact_kalman_filter_on_linear_gaussian_probe(form):
    rng = np.random.default_rng(2024)
    A, B, Q, R = linear_system(rng)
    m0, P0 = rng.normal(size=4), random_spd(rng, 4)
    xs, ws, acts, firsts = simulate(rng, A, B, Q, R, m0, P0, T=60, p_missing=0.4)
    want_means, want_covs, want_lls = textbook_filter(A, B, Q, R, m0, P0, xs, ws, acts, firsts)

    with jax.enable_x64(True):
        A_, B_, Q_ = jnp.asarray(A), jnp.asarray(B), jnp.asarray(Q)

        def predict(belief, action):
            return Belief(A_ @ belief.mean + B_ @ action, A_ @ belief.cov @ A_.T + Q_)

        initial = Belief(jnp.asarray(m0), jnp.asarray(P0))
        start = Belief(jnp.zeros(4), jnp.eye(4))
        run = jax.jit(lambda *a: filter_sequence(predict, initial, start, *a, form=form))
        _, (posteriors, _priors, lls) = run(
            jnp.asarray(xs), jnp.asarray(ws), jnp.asarray(acts), jnp.asarray(firsts), jnp.asarray(R)
        )
    assert ws.mean() > 0.4 and ws.mean() < 0.8  # masks really vary
    np.testing.assert_allclose(posteriors.mean, want_means, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(posteriors.cov, want_covs, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(lls, want_lls, rtol=1e-8, atol=1e-8)


def test_filter_sequence_matches_tfp_linear_gaussian_ssm_with_step_masks():
    from tensorflow_probability.substrates import jax as tfp

    tfd = tfp.distributions
    rng = np.random.default_rng(5)
    A, _, Q, R = linear_system(rng)
    m0, P0 = rng.normal(size=4), random_spd(rng, 4)
    T = 40
    xs, _, _, _ = simulate(rng, A, np.zeros((4, 1)), Q, R, m0, P0, T=T, p_missing=0.0)
    step_missing = rng.uniform(size=T) < 0.3  # whole-step masks (TFP: True = missing)
    with jax.enable_x64(True):
        model = tfd.LinearGaussianStateSpaceModel(
            num_timesteps=T,
            transition_matrix=jnp.asarray(A),
            transition_noise=tfd.MultivariateNormalTriL(jnp.zeros(4), jnp.linalg.cholesky(jnp.asarray(Q))),
            observation_matrix=jnp.eye(4),
            observation_noise=tfd.MultivariateNormalTriL(jnp.zeros(4), jnp.linalg.cholesky(jnp.asarray(R))),
            initial_state_prior=tfd.MultivariateNormalTriL(jnp.asarray(m0), jnp.linalg.cholesky(jnp.asarray(P0))),
        )
        filtered = model.forward_filter(jnp.asarray(xs), mask=jnp.asarray(step_missing))
        A_, Q_ = jnp.asarray(A), jnp.asarray(Q)

        def predict(belief, action):
            return Belief(A_ @ belief.mean, A_ @ belief.cov @ A_.T + Q_)

        ws = np.repeat(~step_missing[:, None], 4, axis=1)
        firsts = np.zeros(T, bool)
        firsts[0] = True
        _, (posteriors, _, lls) = filter_sequence(
            predict,
            Belief(jnp.asarray(m0), jnp.asarray(P0)),
            Belief(jnp.zeros(4), jnp.eye(4)),
            jnp.asarray(xs * ws),
            jnp.asarray(ws),
            jnp.zeros((T, 1)),
            jnp.asarray(firsts),
            jnp.asarray(R),
        )
    np.testing.assert_allclose(posteriors.mean, filtered.filtered_means, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(posteriors.cov, filtered.filtered_covs, rtol=1e-7, atol=1e-8)
    observed = ~step_missing
    np.testing.assert_allclose(lls[observed], filtered.log_likelihoods[observed], rtol=1e-7, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(lls)[step_missing], 0.0)
