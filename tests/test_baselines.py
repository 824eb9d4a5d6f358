"""The paper's baselines on hand-made inputs: each imputation rule, step by step.

FA carries values forward and resets at episode starts; BMI's conditional Gaussian matches
a float64 reference; EI's prediction, rule and loss; the LSTM methods reset their state at
episode starts and (``adr`` only) read the previous action.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bippo_jax.config import make_config
from bippo_jax.methods import StepInput
from bippo_jax.methods.bayesian_imputation import BayesianImputer
from bippo_jax.methods.fill_adjacent import FillAdjacentImputer
from bippo_jax.networks import cholesky_from_raw
from bippo_jax.train import make_agent

D, A = 4, 2
NOISE_VAR = jnp.full((D,), 1e-4)


def step_input(obs, mask, is_first, prev_action=None, key=0):
    return StepInput(
        obs=jnp.asarray(np.asarray(obs) * np.asarray(mask), jnp.float32),
        mask=jnp.asarray(mask, bool),
        clean_obs=jnp.zeros(D),
        prev_action=jnp.zeros(A) if prev_action is None else jnp.asarray(prev_action, jnp.float32),
        is_first=jnp.asarray(is_first),
        key=jax.random.PRNGKey(key),
    )


def no_first_layer(s):
    raise AssertionError("this method must not use the policy's first layer")


def test_fill_adjacent_carries_the_last_observed_value_and_resets_at_episode_start():
    fa = FillAdjacentImputer()
    state = fa.initial_state({}, D, A)
    steps = [  # (obs, mask, is_first) -> expected imputation
        ([1.0, 2.0, 3.0, 4.0], [1, 0, 1, 0], True, [1.0, 0.0, 3.0, 0.0]),  # first step: mean (0)
        ([5.0, 6.0, 7.0, 8.0], [0, 1, 0, 0], False, [1.0, 6.0, 3.0, 0.0]),
        ([9.0, 9.0, 9.0, 9.0], [0, 0, 0, 0], False, [1.0, 6.0, 3.0, 0.0]),  # two missing steps in a row
        ([0.5, 9.0, 9.0, 9.0], [1, 0, 0, 0], False, [0.5, 6.0, 3.0, 0.0]),
        ([9.0, 9.0, 2.5, 9.0], [0, 0, 1, 0], True, [0.0, 0.0, 2.5, 0.0]),  # new episode: nothing carried
    ]
    for obs, mask, first, want in steps:
        state, out = fa.step({}, state, step_input(obs, mask, first), NOISE_VAR, no_first_layer)
        np.testing.assert_array_equal(out.state, want)
        np.testing.assert_array_equal(state, want)


def _reference_conditional(mean, cov, obs, mask, noise_var):
    """Textbook float64 conditional of the missing block given the noisy observed block."""
    o, m = mask.astype(bool), ~mask.astype(bool)
    c_oo = cov[np.ix_(o, o)] + np.diag(noise_var[o])
    c_mo = cov[np.ix_(m, o)]
    gain = c_mo @ np.linalg.inv(c_oo)
    return mean[m] + gain @ (obs[o] - mean[o]), cov[np.ix_(m, m)] - gain @ c_mo.T


def test_bmi_draws_from_the_conditional_gaussian_of_the_missing_part():
    rng = np.random.default_rng(0)
    imputer = BayesianImputer(num_imputations=40_000)
    raw = jnp.asarray(rng.normal(0.0, 0.7, size=D * (D + 1) // 2), jnp.float32)
    params = {"model": {"params": {"mean": jnp.asarray([0.5, -1.0, 2.0, 0.0]), "chol": raw}}}
    chol = np.asarray(cholesky_from_raw(raw, D, 0.0), np.float64)
    cov = chol @ chol.T
    obs = np.array([1.5, 0.0, 0.0, -0.7])
    mask = np.array([1, 0, 0, 1])
    noise = np.full(D, 0.05)
    _, out = imputer.step(params, (), step_input(obs, mask, False, key=3), jnp.asarray(noise), no_first_layer)
    draws = np.asarray(out.state, np.float64)
    assert draws.shape == (40_000, D)
    np.testing.assert_array_equal(draws[:, mask == 1], np.broadcast_to(np.float32(obs[mask == 1]), (40_000, 2)))
    want_mean, want_cov = _reference_conditional(np.array([0.5, -1.0, 2.0, 0.0]), cov, obs, mask, noise)
    np.testing.assert_allclose(np.asarray(out.imputed)[mask == 0], want_mean, rtol=1e-4, atol=1e-5)
    missing = draws[:, mask == 0]
    # Monte Carlo: 40k draws give the mean to ~0.5% of the std and the covariance to ~1.5%.
    scale = np.sqrt(np.diag(want_cov))
    np.testing.assert_allclose(missing.mean(0), want_mean, atol=0.03 * scale.max())
    np.testing.assert_allclose(np.cov(missing.T), want_cov, atol=0.05 * scale.max() ** 2)
    # its loss is the observed-data likelihood under N(m, C + Σε)
    o = mask == 1
    c_oo = cov[np.ix_(o, o)] + np.diag(noise[o])
    r = obs[o] - np.array([0.5, -1.0, 2.0, 0.0])[o]
    nll = 0.5 * (r @ np.linalg.solve(c_oo, r) + np.linalg.slogdet(c_oo)[1] + 2 * np.log(2 * np.pi))
    np.testing.assert_allclose(float(out.loss), nll, rtol=1e-4)


def test_bmi_acts_on_the_average_of_its_k_imputations_and_redraws_the_same_with_the_same_key():
    agent = make_agent(make_config({"method": "bmi", "num_imputations": 3}), D, A)
    params = agent.init(jax.random.PRNGKey(0))
    inp = step_input([1.0, 2.0, 3.0, 4.0], [1, 0, 0, 1], False, key=7)
    _, out = agent.step(params, (), inp, NOISE_VAR)
    imputations = out.imputation.state
    assert imputations.shape == (3, D)
    locs = [agent.actor_critic.apply(params["actor_critic"], s, out.imputation.extra)[0] for s in imputations]
    np.testing.assert_allclose(out.loc, np.mean(locs, 0), rtol=1e-5, atol=1e-6)
    _, again = agent.step(params, (), inp, NOISE_VAR)
    np.testing.assert_array_equal(again.imputation.state, imputations)  # the update re-runs the same draws
    _, other = agent.step(params, (), inp._replace(key=jax.random.PRNGKey(8)), NOISE_VAR)
    assert not np.allclose(other.imputation.state[:, 1], imputations[:, 1])


def test_exception_imputation_fills_missing_dimensions_with_its_prediction():
    agent = make_agent(make_config({"method": "ei"}), D, A)
    params = agent.init(jax.random.PRNGKey(0))
    imputer = agent.imputer
    obs, mask = np.array([1.0, 2.0, 3.0, 4.0]), np.array([1, 0, 1, 0])
    # an episode start: missing dimensions take the mean (0), nothing is scored
    state, out = imputer.step(params["imputer"], jnp.full(D, 9.0), step_input(obs, mask, True), NOISE_VAR, None)
    np.testing.assert_array_equal(state, [1.0, 0.0, 3.0, 0.0])
    assert float(out.loss) == 0.0
    # later: missing dimensions take f(ŝ_{t−1}, a_{t−1}); the loss scores f on the observed ones
    previous, action = jnp.array([0.5, -0.5, 1.0, 2.0]), jnp.array([0.3, -0.2])
    from bippo_jax.networks import StatePredictor

    predicted = np.asarray(StatePredictor(D, 64).apply(params["imputer"]["predictor"], previous, action))
    obs2, mask2 = np.array([0.7, 5.0, 5.0, -1.0]), np.array([1, 0, 0, 1])
    state, out = imputer.step(params["imputer"], previous, step_input(obs2, mask2, False, action), NOISE_VAR, None)
    np.testing.assert_allclose(state, np.where(mask2, obs2, predicted), rtol=1e-6)
    want_loss = ((obs2[0] - predicted[0]) ** 2 + (obs2[3] - predicted[3]) ** 2) / 2
    np.testing.assert_allclose(float(out.loss), want_loss, rtol=1e-5)

    def loss(p, prev):
        return imputer.step(p, prev, step_input(obs2, mask2, False, action), NOISE_VAR, None)[1].loss

    grad_params, grad_prev = jax.grad(loss, argnums=(0, 1))(params["imputer"], previous)
    assert float(jnp.abs(grad_prev).sum()) == 0.0  # one-step targets: ŝ_{t−1} is held fixed
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grad_params)) > 0


@pytest.mark.parametrize("method", ["dr", "adr"])
def test_recurrent_state_resets_at_episode_start_and_adr_reads_the_previous_action(method):
    agent = make_agent(make_config({"method": method, "lstm_size": 8}), D, A)
    params = agent.init(jax.random.PRNGKey(0))
    obs, mask = [1.0, 2.0, 3.0, 4.0], [1, 0, 1, 1]
    carried = (jnp.full(8, 0.7), jnp.full(8, -0.4))
    fresh = agent.initial_state(params)
    first = step_input(obs, mask, True)
    state_a, out_a = agent.step(params, carried, first, NOISE_VAR)
    state_b, out_b = agent.step(params, fresh, first, NOISE_VAR)
    np.testing.assert_array_equal(out_a.loc, out_b.loc)  # the carried memory is dropped
    np.testing.assert_array_equal(state_a[1], state_b[1])
    later = step_input(obs, mask, False)
    _, out_c = agent.step(params, carried, later, NOISE_VAR)
    assert not np.allclose(out_c.imputation.state, out_b.imputation.state)  # …and used otherwise
    # the mask is an input: the same values with another mask give another output
    _, out_m = agent.step(params, fresh, step_input(obs, [1, 1, 1, 1], True), NOISE_VAR)
    assert not np.allclose(out_m.imputation.state, out_b.imputation.state)
    _, out_act = agent.step(params, fresh, step_input(obs, mask, True, prev_action=[0.9, -0.9]), NOISE_VAR)
    reads_action = not np.allclose(out_act.imputation.state, out_b.imputation.state)
    assert reads_action == (method == "adr")


def test_recurrent_gradients_flow_through_time_into_the_lstm():
    agent = make_agent(make_config({"method": "dr", "lstm_size": 8}), D, A)
    params = agent.init(jax.random.PRNGKey(0))
    T = 5
    rng = np.random.default_rng(0)
    inputs = StepInput(
        obs=jnp.asarray(rng.normal(size=(T, D)), jnp.float32),
        mask=jnp.ones((T, D), bool),
        clean_obs=jnp.zeros((T, D)),
        prev_action=jnp.zeros((T, A)),
        is_first=jnp.zeros((T,), bool).at[0].set(True),
        key=jax.random.split(jax.random.PRNGKey(0), T),
    )

    def last_value_wrt_first_obs(first_obs):
        seq = inputs._replace(obs=inputs.obs.at[0].set(first_obs))
        _, out = agent.unroll(params, agent.initial_state(params), seq, NOISE_VAR)
        return out.value[-1]

    grad = jax.grad(last_value_wrt_first_obs)(inputs.obs[0])
    assert float(jnp.abs(grad).sum()) > 0  # V at step 5 depends on x_1: BPTT over the sequence
