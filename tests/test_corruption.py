"""Corruption: missing rates, the MAR bound, noise scale, fresh masks every step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bippo_jax import corruption

D, A, N = 6, 3, 20_000


def sample_many(mechanism, eta, sigma, prev_obs, prev_action, key=0):
    coefficients = corruption.init_mar_coefficients(jax.random.PRNGKey(42), D, A)
    keys = jax.random.split(jax.random.PRNGKey(key), prev_obs.shape[0])
    clean = jnp.ones((prev_obs.shape[0], D))

    def one(k, x_prev, a_prev, s):
        p = corruption.missing_probability(mechanism, jnp.float32(eta), x_prev, a_prev, coefficients)
        return corruption.corrupt(k, s, p, jnp.float32(sigma)) + (p,)

    return jax.jit(jax.vmap(one))(keys, prev_obs, prev_action, clean)


@pytest.mark.parametrize("eta", [0.0, 0.1, 0.3, 0.6])
def test_mcar_missing_rate_matches_eta(eta):
    obs, mask, _ = sample_many("mcar", eta, 1.0, jnp.zeros((N, D)), jnp.zeros((N, A)))
    rate = 1.0 - np.asarray(mask).mean(0)
    np.testing.assert_allclose(rate, eta, atol=4 * np.sqrt(max(eta * (1 - eta), 1e-9) / N) + 1e-9)
    np.testing.assert_array_equal(np.asarray(obs)[~np.asarray(mask)], 0.0)


@pytest.mark.parametrize("eta", [0.1, 0.3])
def test_mar_missing_rate_never_exceeds_eta_and_depends_on_history(eta):
    rng = np.random.default_rng(0)
    prev_obs = jnp.asarray(rng.normal(size=(N, D)) * 3.0, jnp.float32)
    prev_action = jnp.asarray(rng.uniform(-1, 1, size=(N, A)), jnp.float32)
    _, mask, p_missing = sample_many("mar", eta, 1.0, prev_obs, prev_action)
    p_missing = np.asarray(p_missing)
    assert p_missing.max() <= eta + 1e-6  # η is the maximum missing probability
    assert p_missing.min() >= 1.0 - np.sqrt(1.0 - eta) - 1e-6  # the Bernoulli part alone: ζ
    assert p_missing.std() > 1e-3  # it really depends on (x̄, a): MAR, not MCAR
    rate = 1.0 - np.asarray(mask).mean(0)
    assert np.all(rate <= eta + 4 * np.sqrt(eta * (1 - eta) / N))


def test_mar_zeta_gives_eta_as_maximum():
    eta = jnp.array([0.0, 0.1, 0.2, 0.3])
    zeta = corruption.mar_zeta(eta)
    np.testing.assert_allclose(1 - (1 - zeta) ** 2, eta, atol=1e-7)


@pytest.mark.parametrize("sigma", [0.1, 1.0])
def test_noise_std_is_sigma_times_one_hundredth(sigma):
    obs, mask, _ = sample_many("mcar", 0.0, sigma, jnp.zeros((N, D)), jnp.zeros((N, A)))
    noise = np.asarray(obs) - 1.0
    np.testing.assert_allclose(noise.std(0), sigma * 0.01, rtol=0.05)
    np.testing.assert_allclose(noise.mean(0), 0.0, atol=5 * sigma * 0.01 / np.sqrt(N))


def test_masks_change_every_step():
    key = jax.random.PRNGKey(1)
    masks = []
    for _t in range(20):
        key, k = jax.random.split(key)
        _, m = corruption.corrupt(k, jnp.ones(D), jnp.full(D, 0.3), jnp.float32(1.0))
        masks.append(np.asarray(m))
    masks = np.array(masks)
    changed = (masks[1:] != masks[:-1]).any(1).mean()
    assert changed > 0.7


def test_unknown_mechanism_is_an_error():
    coefficients = corruption.init_mar_coefficients(jax.random.PRNGKey(0), D, A)
    with pytest.raises(ValueError, match="mcar, mar"):
        corruption.missing_probability("mnar", 0.1, jnp.zeros(D), jnp.zeros(A), coefficients)
