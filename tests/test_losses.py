"""Losses and normalizer against hand-computed values."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from bippo_jax import losses, normalization


def test_gae_hand_computed_with_termination_and_truncation():
    gamma, lam = 0.9, 0.5
    # one env, four steps: step 1 terminates, step 3 is truncated
    rewards = jnp.array([[1.0], [2.0], [3.0], [4.0]])
    values = jnp.array([[0.5], [1.0], [1.5], [2.0]])
    terminations = jnp.array([[0.0], [1.0], [0.0], [0.0]])
    truncations = jnp.array([[0.0], [0.0], [0.0], [1.0]])
    bootstrap = jnp.array([10.0])
    adv, targets = losses.gae(rewards, values, bootstrap, terminations, truncations, gamma, lam)
    # step 3 truncated: δ3 = 0, Â3 = 0
    # step 2: δ2 = 3 + 0.9·2.0 − 1.5 = 3.3; the chain stops at the truncated step: Â2 = 3.3 + 0.45·0 = 3.3
    # step 1 terminates: δ1 = 2 − 1 = 1; Â1 = 1
    # step 0: δ0 = 1 + 0.9·1.0 − 0.5 = 1.4; Â0 = 1.4 + 0.45·1 = 1.85
    np.testing.assert_allclose(adv[:, 0], [1.85, 1.0, 3.3, 0.0], rtol=1e-6)
    np.testing.assert_allclose(targets[:, 0], [2.35, 2.0, 4.8, 2.0], rtol=1e-6)


def test_gae_bootstraps_the_last_step():
    adv, _ = losses.gae(
        jnp.array([[1.0]]), jnp.array([[2.0]]), jnp.array([5.0]), jnp.zeros((1, 1)), jnp.zeros((1, 1)), 0.9, 0.95
    )
    np.testing.assert_allclose(adv[0, 0], 1.0 + 0.9 * 5.0 - 2.0, rtol=1e-6)


def test_gae_in_windows_hand_computed():
    """Two windows of two steps: the first bootstraps from V_2, not from its own chain."""
    gamma, lam = 0.9, 0.5
    rewards = jnp.array([[1.0], [2.0], [3.0], [4.0]])
    values = jnp.array([[0.5], [1.0], [1.5], [2.0]])
    none = jnp.zeros((4, 1))
    adv, targets = losses.gae(rewards, values, jnp.array([10.0]), none, none, gamma, lam, window=2)
    # window 2: δ3 = 4 + 0.9·10 − 2 = 11, Â3 = 11; δ2 = 3 + 0.9·2 − 1.5 = 3.3, Â2 = 3.3 + 0.45·11 = 8.25
    # window 1 ends at step 1, bootstrapped from V_2 = 1.5: δ1 = 2 + 0.9·1.5 − 1 = 2.35, Â1 = 2.35;
    # δ0 = 1 + 0.9·1 − 0.5 = 1.4, Â0 = 1.4 + 0.45·2.35 = 2.4575
    np.testing.assert_allclose(adv[:, 0], [2.4575, 2.35, 8.25, 11.0], rtol=1e-6)
    np.testing.assert_allclose(targets[:, 0], adv[:, 0] + values[:, 0], rtol=1e-6)
    whole = losses.gae(rewards, values, jnp.array([10.0]), none, none, gamma, lam)
    one_window = losses.gae(rewards, values, jnp.array([10.0]), none, none, gamma, lam, window=4)
    np.testing.assert_array_equal(np.asarray(one_window), np.asarray(whole))


def test_gae_in_windows_equals_gae_of_each_window_bootstrapped_from_the_next_value():
    rng = np.random.default_rng(0)
    steps, envs, window = 20, 3, 5
    rewards, values = (jnp.asarray(rng.normal(size=(steps, envs)), jnp.float32) for _ in range(2))
    bootstrap = jnp.asarray(rng.normal(size=(envs,)), jnp.float32)
    terminations = jnp.asarray(rng.uniform(size=(steps, envs)) < 0.1, jnp.float32)
    truncations = jnp.asarray(rng.uniform(size=(steps, envs)) < 0.1, jnp.float32) * (1.0 - terminations)
    adv, targets = losses.gae(rewards, values, bootstrap, terminations, truncations, 0.97, 0.95, window=window)
    for start in range(0, steps, window):
        end = start + window
        next_value = values[end] if end < steps else bootstrap
        part = slice(start, end)
        expected = losses.gae(
            rewards[part], values[part], next_value, terminations[part], truncations[part], 0.97, 0.95
        )
        np.testing.assert_allclose(adv[part], expected[0], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(targets[part], expected[1], rtol=1e-6, atol=1e-6)


def test_clipped_surrogate_hand_computed():
    old = jnp.log(jnp.array([0.5, 0.5, 0.5]))
    new = jnp.log(jnp.array([0.75, 0.25, 0.55]))  # ratios 1.5, 0.5, 1.1
    adv = jnp.array([1.0, -2.0, 3.0])
    objective, kl, clip_fraction = losses.clipped_surrogate(new, old, adv, 0.2)
    # min(1.5·1, 1.2·1) = 1.2; min(0.5·−2, 0.8·−2) = −1.6; min(1.1·3, 1.1·3) = 3.3
    np.testing.assert_allclose(objective, (1.2 - 1.6 + 3.3) / 3, rtol=1e-6)
    ratios = np.array([1.5, 0.5, 1.1])
    np.testing.assert_allclose(kl, np.mean(ratios - 1 - np.log(ratios)), rtol=1e-5)
    np.testing.assert_allclose(clip_fraction, 2 / 3, rtol=1e-6)


def test_value_loss_and_joint_objective():
    np.testing.assert_allclose(losses.value_loss(jnp.array([1.0, 3.0]), jnp.array([0.0, 1.0])), 0.5 * 2.5)
    j = losses.joint_objective(2.0, 3.0, -4.0, 0.5, value_coef=1.0, model_coef=0.5, entropy_coef=0.1)
    np.testing.assert_allclose(j, -2.0 + 3.0 + 2.0 - 0.05, rtol=1e-6)


def test_normalizer_counts_only_observed_entries():
    rng = np.random.default_rng(0)
    x = rng.normal(loc=[1.0, -2.0, 5.0], scale=[1.0, 3.0, 0.5], size=(500, 3))
    mask = rng.uniform(size=x.shape) > np.array([0.0, 0.5, 0.9])
    stats = normalization.init_stats(3)
    for chunk in np.array_split(np.arange(500), 7):  # several merges
        stats = normalization.update_stats(stats, jnp.asarray(x[chunk] * mask[chunk]), jnp.asarray(mask[chunk]))
    for i in range(3):
        seen = x[mask[:, i], i]
        np.testing.assert_allclose(stats.count[i], len(seen))
        np.testing.assert_allclose(stats.mean[i], seen.mean(), rtol=1e-5)
        np.testing.assert_allclose(normalization.std(stats)[i], seen.std(), rtol=1e-4)
    z = normalization.normalize(stats, jnp.asarray(x * mask), jnp.asarray(mask))
    np.testing.assert_array_equal(np.asarray(z)[~mask], 0.0)


def test_normalizer_never_observed_dimension_is_identity():
    stats = normalization.update_stats(normalization.init_stats(2), jnp.ones((4, 2)), jnp.array([[1, 0]] * 4, bool))
    np.testing.assert_allclose(normalization.std(stats), [normalization.STD_MIN, 1.0])
    np.testing.assert_allclose(stats.mean, [1.0, 0.0])


def test_each_term_is_clipped_on_its_own():
    """A huge model gradient must not shrink the actor-critic's (a joint clip would)."""
    actor_critic = {"w": jnp.array([0.3, 0.4]), "m": jnp.zeros(1)}  # norm 0.5: under the clip
    model = {"w": jnp.zeros(2), "m": jnp.array([100.0])}  # norm 100: clipped to 1
    clipped = losses.clip_each_by_global_norm([actor_critic, model], 1.0)
    np.testing.assert_allclose(clipped["w"], [0.3, 0.4], rtol=1e-6)
    np.testing.assert_allclose(clipped["m"], [1.0], rtol=1e-6)
    joint = {"w": jnp.array([0.3, 0.4]), "m": jnp.array([100.0])}
    np.testing.assert_allclose(losses.clip_each_by_global_norm([joint], 1.0)["w"], [0.003, 0.004], rtol=1e-4)


def test_brax_advantage_hand_computed():
    """Brax's PPO: Â_t = r_t + γ (1 − term_t) v_{t+1} − V_t, v = GAE's value targets."""
    gamma, lam = 0.9, 0.5
    rewards = jnp.array([[1.0], [2.0], [3.0], [4.0]])
    values = jnp.array([[0.5], [1.0], [1.5], [2.0]])
    terminations = jnp.array([[0.0], [1.0], [0.0], [0.0]])
    truncations = jnp.array([[0.0], [0.0], [0.0], [1.0]])
    args = (rewards, values, jnp.array([10.0]), terminations, truncations, gamma, lam)
    adv, targets = losses.gae(*args, estimator="brax")
    # GAE's targets (test above): v = [2.35, 2.0, 4.8, 2.0]
    # step 3 truncated: 0; step 2: 3 + 0.9·v3 − 1.5 = 3.3 (v3 = V3 = 2: Â3 = 0)
    # step 1 terminates: 2 − 1 = 1; step 0: 1 + 0.9·v1 − 0.5 = 1 + 1.8 − 0.5 = 2.3
    np.testing.assert_allclose(adv[:, 0], [2.3, 1.0, 3.3, 0.0], rtol=1e-6)
    np.testing.assert_allclose(targets, losses.gae(*args)[1], rtol=1e-6)


def test_brax_advantage_in_windows_bootstraps_each_window_from_the_next_value():
    gamma, lam = 0.9, 0.5
    rewards = jnp.array([[1.0], [2.0], [3.0], [4.0]])
    values = jnp.array([[0.5], [1.0], [1.5], [2.0]])
    none = jnp.zeros((4, 1))
    adv, _ = losses.gae(rewards, values, jnp.array([10.0]), none, none, gamma, lam, window=2, estimator="brax")
    # GAE in windows (above): Â = [2.4575, 2.35, 8.25, 11.0], so v = [2.9575, 3.35, 9.75, 13.0]
    # step 3 (segment end): 4 + 0.9·10 − 2 = 11; step 2: 3 + 0.9·v3 − 1.5 = 13.2
    # step 1 (window end, v_2 not reached): 2 + 0.9·V_2 − 1 = 2.35; step 0: 1 + 0.9·v1 − 0.5 = 3.515
    np.testing.assert_allclose(adv[:, 0], [3.515, 2.35, 13.2, 11.0], rtol=1e-6)


def test_brax_advantage_is_gae_at_lambda_one():
    rng = np.random.default_rng(1)
    steps, envs = 12, 3
    rewards, values = (jnp.asarray(rng.normal(size=(steps, envs)), jnp.float32) for _ in range(2))
    bootstrap = jnp.asarray(rng.normal(size=(envs,)), jnp.float32)
    terminations = jnp.asarray(rng.uniform(size=(steps, envs)) < 0.2, jnp.float32)
    truncations = jnp.asarray(rng.uniform(size=(steps, envs)) < 0.2, jnp.float32) * (1.0 - terminations)
    args = (rewards, values, bootstrap, terminations, truncations, 0.97, 1.0)
    np.testing.assert_allclose(
        losses.gae(*args, window=4, estimator="brax")[0], losses.gae(*args, window=4)[0], rtol=1e-5, atol=1e-6
    )
