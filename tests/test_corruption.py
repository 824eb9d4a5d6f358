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


def simulate_chain(mechanism, eta, burst_length, steps, episode_length=None, key=3, batch=64):
    """Masks [steps, batch, D] of one sensor chain per (env, dim), episodes of ``episode_length``
    steps (None: one episode), drawn as the rollout draws them (missing_probability, corrupt)."""
    coefficients = corruption.init_mar_coefficients(jax.random.PRNGKey(0), D, A)
    length = None if burst_length is None else jnp.float32(burst_length)

    def one(prev_mask, first, k):
        p = corruption.missing_probability(
            mechanism, jnp.float32(eta), jnp.zeros(D), jnp.zeros(A), coefficients, prev_mask, first, length
        )
        return corruption.corrupt(k, jnp.ones(D), p, jnp.float32(0.0))[1]

    def step(prev_mask, inputs):
        t, k = inputs
        first = t == 0 if episode_length is None else t % episode_length == 0
        mask = jax.vmap(one, in_axes=(0, None, 0))(prev_mask, first, jax.random.split(k, batch))
        return mask, mask

    keys = jax.random.split(jax.random.PRNGKey(key), steps)
    _, masks = jax.jit(lambda: jax.lax.scan(step, jnp.ones((batch, D), bool), (jnp.arange(steps), keys)))()
    return np.asarray(masks)


def failure_runs(missing: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive True along axis 0 of [T, ...], each series on its own,
    counting only the runs that start and end inside the series (no censored ones)."""
    series = missing.reshape(missing.shape[0], -1).T
    lengths = []
    for s in series:
        padded = np.concatenate([[False], s, [False]]).astype(np.int8)
        starts, ends = np.flatnonzero(np.diff(padded) == 1), np.flatnonzero(np.diff(padded) == -1)
        inside = (starts > 0) & (ends < len(s))
        lengths.append(ends[inside] - starts[inside])
    return np.concatenate(lengths)


@pytest.mark.parametrize("eta,burst_length", [(0.3, 5.0), (0.3, 20.0), (0.1, 20.0)])
def test_burst_keeps_the_missing_ratio_and_lasts_L_over_one_minus_eta(eta, burst_length):
    masks = simulate_chain("burst", eta, burst_length, steps=4000)
    missing = ~masks
    # the stationary ratio, at the first step and over the whole draw
    np.testing.assert_allclose(missing[0].mean(), eta, atol=4 * np.sqrt(eta * (1 - eta) / missing[0].size))
    # correlated draws: the standard error grows by about sqrt((1 + ρ) / (1 − ρ)), ρ = 1 − 1/L
    rho = 1.0 - 1.0 / burst_length
    se = np.sqrt(eta * (1 - eta) / missing.size * (1 + rho) / (1 - rho))
    np.testing.assert_allclose(missing.mean(), eta, atol=4 * se)
    # a failure lasts a geometric number of steps, mean L / (1 − η)
    runs = failure_runs(missing)
    mean_run = burst_length / (1.0 - eta)
    run_se = np.sqrt(mean_run * (mean_run - 1.0) / runs.size)
    np.testing.assert_allclose(runs.mean(), mean_run, atol=4 * run_se)
    # lag-one correlation of the failure indicator, 1 − 1/L
    x = missing.astype(np.float64) - missing.mean()
    lag1 = (x[1:] * x[:-1]).mean() / x.var()
    np.testing.assert_allclose(lag1, rho, atol=0.02)


def test_burst_with_L_one_draws_the_very_masks_of_mcar():
    # the same keys give the same masks: L = 1 is MCAR in distribution, and here even draw for draw
    np.testing.assert_array_equal(simulate_chain("burst", 0.3, 1.0, steps=300), simulate_chain("mcar", 0.3, None, 300))


def test_dead_is_burst_with_an_infinite_length_draw_for_draw():
    # the protocol and evaluate execute mcar, burst and dead as one program on this identity
    dead = simulate_chain("dead", 0.3, None, steps=200, episode_length=50)
    np.testing.assert_array_equal(simulate_chain("burst", 0.3, np.inf, steps=200, episode_length=50), dead)


def test_mcar_failures_last_one_over_one_minus_eta():
    # the reference that burst's L = 1 reproduces (and that its run length formula generalizes)
    runs = failure_runs(~simulate_chain("mcar", 0.3, None, steps=2000))
    np.testing.assert_allclose(runs.mean(), 1 / 0.7, rtol=0.02)


def test_dead_sensors_stay_as_drawn_for_the_whole_episode():
    episode_length = 50
    masks = simulate_chain("dead", 0.3, None, steps=20 * episode_length, episode_length=episode_length)
    episodes = masks.reshape(20, episode_length, *masks.shape[1:])
    assert (episodes == episodes[:, :1]).all()  # constant within an episode
    firsts = episodes[:, 0]
    np.testing.assert_allclose(1 - firsts.mean(), 0.3, atol=4 * np.sqrt(0.21 / firsts.size))
    assert (firsts[1:] != firsts[:-1]).mean() > 0.3  # redrawn at every episode start (2·η·(1−η) = 0.42)


def test_a_persistent_mechanism_needs_the_previous_mask():
    coefficients = corruption.init_mar_coefficients(jax.random.PRNGKey(0), D, A)
    with pytest.raises(ValueError, match="previous mask"):
        corruption.missing_probability("burst", 0.1, jnp.zeros(D), jnp.zeros(A), coefficients)


def test_unknown_mechanism_is_an_error():
    coefficients = corruption.init_mar_coefficients(jax.random.PRNGKey(0), D, A)
    with pytest.raises(ValueError, match="mcar, mar, burst, dead"):
        corruption.missing_probability("mnar", 0.1, jnp.zeros(D), jnp.zeros(A), coefficients)
