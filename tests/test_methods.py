"""Imputers on hand-made inputs: BI's belief reset, renormalization and parameter sharing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bippo_jax import normalization
from bippo_jax.belief import Belief
from bippo_jax.config import make_config
from bippo_jax.methods import StepInput
from bippo_jax.methods.bi import BeliefImputer
from bippo_jax.networks import ActorCritic
from bippo_jax.train import make_agent

D, A = 4, 2


def step_input(obs, mask, is_first, prev_action=None):
    return StepInput(
        obs=jnp.asarray(obs, jnp.float32),
        mask=jnp.asarray(mask, bool),
        clean_obs=jnp.zeros(D),
        prev_action=jnp.zeros(A) if prev_action is None else prev_action,
        is_first=jnp.asarray(is_first),
    )


def test_bi_resets_to_the_learned_initial_belief_at_episode_start():
    agent = make_agent(make_config({"method": "bi"}), D, A)
    params = agent.init(jax.random.PRNGKey(0))
    noise_var = jnp.full((D,), 1e-4)
    far_away = Belief(mean=jnp.full((D,), 50.0), cov=jnp.eye(D) * 1e-6)
    nothing_seen = step_input(np.zeros(D), np.zeros(D), True)
    state, out = agent.step(params, far_away, nothing_seen, noise_var)
    # all missing at an episode start: the belief is b̃_1 = N(0, I) (its initialization)
    np.testing.assert_allclose(state.mean, 0.0, atol=1e-6)
    np.testing.assert_allclose(state.cov, np.eye(D), atol=1e-5)
    np.testing.assert_allclose(out.imputation.loss, 0.0, atol=1e-6)  # nothing observed, nothing scored
    # not an episode start: the prediction from the carried belief is used instead
    state2, _ = agent.step(params, far_away, step_input(np.zeros(D), np.zeros(D), False), noise_var)
    assert float(jnp.abs(state2.mean - 50.0).max()) < 1.0


def test_bi_belief_follows_observed_dimensions_and_keeps_uncertainty_on_missing_ones():
    agent = make_agent(make_config({"method": "bi"}), D, A)
    params = agent.init(jax.random.PRNGKey(1))
    obs = np.array([1.0, -2.0, 0.0, 0.5])
    mask = np.array([1, 1, 0, 1])
    state, out = agent.step(params, agent.initial_state(params), step_input(obs * mask, mask, True), jnp.full(D, 1e-6))
    np.testing.assert_allclose(state.mean[mask == 1], obs[mask == 1], atol=1e-4)
    std = np.asarray(out.imputation.extra)  # belief_features=diag: √diag Σ
    assert std[2] > 0.5 and np.all(std[mask == 1] < 0.01)


def test_a_non_finite_belief_falls_back_to_the_prior_or_restarts_and_is_flagged():
    """``belief.finite_or``: an update that comes out non-finite (float32's Cholesky factor of
    an indefinite S in the runs; here, to force it, a NaN in an observed slot) keeps b̃_t, the
    belief of a step whose observation is missing, and scores nothing; a non-finite carried
    belief restarts."""
    agent = make_agent(make_config({"method": "bi"}), D, A)
    params = agent.init(jax.random.PRNGKey(2))
    carried = Belief(mean=jnp.array([0.3, -0.2, 0.1, 0.0]), cov=jnp.eye(D) * 0.1)
    seen = step_input(np.array([1.0, -1.0, 0.5, 0.2]), np.ones(D), False)
    state, out = agent.step(params, carried, seen, jnp.full((D,), 1e-4))
    assert bool(jnp.all(jnp.isfinite(state.mean))) and float(out.imputation.fallback) == 0.0

    unusable = seen._replace(obs=seen.obs.at[1].set(jnp.nan))  # an update that cannot be computed
    state, out = agent.step(params, carried, unusable, jnp.full((D,), 1e-4))
    prior, _ = agent.step(params, carried, step_input(np.zeros(D), np.zeros(D), False), jnp.full((D,), 1e-4))
    assert float(out.imputation.fallback) == 1.0
    np.testing.assert_array_equal(state.mean, prior.mean)  # everything missing: b_t = b̃_t
    np.testing.assert_array_equal(state.cov, prior.cov)
    assert bool(jnp.all(jnp.isfinite(out.imputation.extra)))  # the policy never sees the NaN
    assert float(out.imputation.loss) == 0.0  # nor the model loss its likelihood

    # a non-finite carried belief restarts the filter from b̃_1, as at an episode start
    overflowed = Belief(mean=jnp.full((D,), jnp.inf), cov=jnp.eye(D))
    state, out = agent.step(params, overflowed, seen, jnp.full((D,), 1e-4))
    restart, restart_out = agent.step(params, carried, seen._replace(is_first=jnp.asarray(True)), jnp.full((D,), 1e-4))
    assert float(out.imputation.fallback) == 1.0 and float(restart_out.imputation.fallback) == 0.0
    np.testing.assert_array_equal(state.mean, restart.mean)
    np.testing.assert_array_equal(state.cov, restart.cov)
    np.testing.assert_array_equal(out.imputation.loss, restart_out.imputation.loss)


def test_bi_renormalize_keeps_the_raw_space_belief():
    imputer = BeliefImputer()
    rng = np.random.default_rng(0)
    old = normalization.update_stats(
        normalization.init_stats(D), jnp.asarray(rng.normal(size=(50, D))), jnp.ones((50, D))
    )
    new = normalization.update_stats(old, jnp.asarray(rng.normal(3.0, 4.0, size=(50, D))), jnp.ones((50, D)))
    z = Belief(mean=jnp.asarray(rng.normal(size=D), jnp.float32), cov=jnp.eye(D) * 0.3 + 0.1)
    z_new = imputer.renormalize(z, old, new)

    def raw(b, stats):
        s = normalization.std(stats)
        return stats.mean + s * b.mean, b.cov * s[:, None] * s[None, :]

    for a, b in zip(raw(z, old), raw(z_new, new), strict=False):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_transition_shares_the_policys_first_layer():
    agent = make_agent(make_config({"method": "bi", "share_first_layer": True}), D, A)
    params = agent.init(jax.random.PRNGKey(0))
    assert "torso" not in params["imputer"]  # no first layer of its own

    def model_nll(p):
        carried = Belief(mean=jnp.full((D,), 0.5), cov=jnp.eye(D))  # μ ≠ 0, so the kernel's gradient is non-zero
        _, out = agent.step(p, carried, step_input(np.ones(D), np.ones(D), False), jnp.full(D, 1e-2))
        return out.imputation.loss

    grads = jax.grad(model_nll)(params)
    torso_grad = grads["actor_critic"]["params"]["torso"]
    assert float(jnp.abs(torso_grad["Dense_0"]["kernel"]).sum()) > 0  # the model loss reaches the shared layer
    # …and the policy head is untouched by the model loss
    assert float(jnp.abs(grads["actor_critic"]["params"]["policy_head"]["Dense_0"]["kernel"]).sum()) == 0
    separate = make_agent(make_config({"method": "bi", "share_first_layer": False}), D, A)
    assert "torso" in separate.init(jax.random.PRNGKey(0))["imputer"]


def test_oracle_sees_clean_state_and_zero_sees_zero_filled_obs():
    config = make_config({"method": "ppo"})
    oracle = make_agent(config, D, A)
    zero = make_agent(make_config({"method": "zero"}), D, A)
    inp = StepInput(
        obs=jnp.array([1.0, 0.0, 0.0, 2.0]),
        mask=jnp.array([1, 0, 0, 1], bool),
        clean_obs=jnp.array([1.0, 5.0, 6.0, 2.0]),
        prev_action=jnp.zeros(A),
        is_first=jnp.array(False),
    )
    for agent, want in ((oracle, inp.clean_obs), (zero, inp.obs)):
        params = agent.init(jax.random.PRNGKey(0))
        _, out = agent.step(params, agent.initial_state(params), inp, jnp.ones(D))
        np.testing.assert_array_equal(out.imputation.state, want)
        assert isinstance(agent.actor_critic, ActorCritic)


def test_uncertainty_features_for_each_belief_features_choice():
    from bippo_jax.methods.bi import belief_feature_dim, uncertainty_features

    cov = jnp.array([[4.0, 1.0], [1.0, 9.0]])
    assert uncertainty_features("mean", cov).shape == (0,)
    np.testing.assert_allclose(uncertainty_features("diag", cov), [2.0, 3.0], rtol=1e-6)
    chol = np.linalg.cholesky(np.asarray(cov) + 1e-6 * np.eye(2))
    np.testing.assert_allclose(uncertainty_features("cholesky", cov), chol[np.tril_indices(2)], rtol=1e-5)
    for kind in ("mean", "diag", "cholesky"):
        assert uncertainty_features(kind, cov).shape == (belief_feature_dim(kind, 2),)


def test_actor_critic_depth_width_and_activation_follow_the_config():
    """Brax's Ant shapes: policy 4 hidden layers of 32, value 5 of 256, swish; the paper's
    default stays 2×64 tanh with the extra (uncertainty) input joining at the second layer."""
    config = make_config(
        {"activation": "swish", "hidden_size": 32, "policy_layers": 4, "value_layers": 5, "value_hidden_size": 256}
        | {"share_first_layer": False, "method": "ppo"}
    )
    params = make_agent(config, D, A).init(jax.random.PRNGKey(0))["actor_critic"]["params"]
    policy = [params["torso"]["Dense_0"]["kernel"].shape] + [
        params["policy_head"][f"Dense_{i}"]["kernel"].shape for i in range(4)
    ]
    value = [params["value_torso"]["Dense_0"]["kernel"].shape] + [
        params["value_head"][f"Dense_{i}"]["kernel"].shape for i in range(5)
    ]
    assert policy == [(D, 32), (32, 32), (32, 32), (32, 32), (32, A)]
    assert value == [(D, 256)] + [(256, 256)] * 4 + [(256, 1)]

    paper = ActorCritic(action_dim=A)
    extra = jnp.ones(3)
    p = paper.init(jax.random.PRNGKey(0), jnp.zeros(D), extra)["params"]
    assert p["policy_head"]["Dense_0"]["kernel"].shape == (64 + 3, 64)
    assert set(p["policy_head"]) == {"Dense_0", "Dense_1"}
    # By hand: value = W2 tanh(W1 [tanh(W0 s + b0), e] + b1) + b2.
    s = jnp.arange(D, dtype=jnp.float32) / D
    t, v = p["torso"]["Dense_0"], p["value_head"]
    h = jnp.tanh(
        jnp.concatenate([jnp.tanh(s @ t["kernel"] + t["bias"]), extra]) @ v["Dense_0"]["kernel"] + v["Dense_0"]["bias"]
    )
    want = (h @ v["Dense_1"]["kernel"] + v["Dense_1"]["bias"])[0]
    np.testing.assert_allclose(paper.apply({"params": p}, s, extra)[2], want, rtol=1e-5)


def test_actor_critic_init_orthogonal_gains_or_lecun_uniform_bounds():
    """``orthogonal``: hidden kernels with orthogonal columns of norm √2, the policy's output
    at 0.01; ``lecun_uniform``: every kernel inside ±√(3 / fan_in), the output too."""
    extra = jnp.zeros(0)
    kernels = {}
    for init in ("orthogonal", "lecun_uniform"):
        net = ActorCritic(action_dim=A, hidden=64, share_first_layer=False, weight_init=init)
        kernels[init] = net.init(jax.random.PRNGKey(0), jnp.zeros(D), extra)["params"]
    ortho = kernels["orthogonal"]
    hidden = np.asarray(ortho["policy_head"]["Dense_0"]["kernel"])  # [64, 64]
    np.testing.assert_allclose(hidden.T @ hidden, 2.0 * np.eye(64), atol=1e-4)
    out = np.asarray(ortho["policy_head"]["Dense_1"]["kernel"])  # [64, A]
    np.testing.assert_allclose(out.T @ out, 1e-4 * np.eye(A), atol=1e-8)
    for name, layer in jax.tree_util.tree_flatten_with_path(kernels["lecun_uniform"])[0]:
        if name[-1].key == "bias":
            np.testing.assert_array_equal(np.asarray(layer), 0.0)
        if name[-1].key != "kernel":  # biases, and the gaussian policy's log σ
            continue
        fan_in, bound = layer.shape[0], np.sqrt(3.0 / layer.shape[0])
        assert np.all(np.abs(np.asarray(layer)) <= bound), name
        # uniform on ±bound: the variance is bound² / 3 = 1 / fan_in (within sampling error)
        assert abs(float(np.var(np.asarray(layer))) * fan_in - 1.0) < 0.5, name
    lecun_out = np.asarray(kernels["lecun_uniform"]["policy_head"]["Dense_1"]["kernel"])
    assert np.abs(lecun_out).max() > 10 * np.abs(out).max()  # no 0.01 gain on the output
    from bippo_jax import config, networks

    assert config.ACTOR_CRITIC_INITS == networks.INITS  # the config's names are the network's


def test_bi_linearized_predict_carries_the_belief_covariance_through_the_jacobian():
    """predict_covariance=linearized: Σ̃ = J Σ Jᵀ + f^Σ with J = ∂f^μ/∂μ, checked against a
    central finite-difference Jacobian; the paper's ``model`` ignores Σ_{t−1}."""
    rng = np.random.default_rng(4)
    nothing_seen = step_input(np.zeros(D), np.zeros(D), False, prev_action=jnp.asarray([0.3, -0.7]))
    noise_var = jnp.full((D,), 1e-4)
    mean = jnp.asarray(rng.normal(size=D), jnp.float32)
    root = rng.normal(size=(D, D)) * 0.5
    previous = Belief(mean=mean, cov=jnp.asarray(root @ root.T + 0.1 * np.eye(D), jnp.float32))
    point = Belief(mean=mean, cov=jnp.zeros((D, D)))
    linearized = make_agent(make_config({"method": "bi", "predict_covariance": "linearized"}), D, A)
    paper = make_agent(make_config({"method": "bi"}), D, A)
    params = linearized.init(jax.random.PRNGKey(2))
    params = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(5), x.shape), params)

    def prior(agent, belief):  # nothing observed: the posterior is the prior b̃
        return agent.step(params, belief, nothing_seen, noise_var)[0]

    noise_only = prior(linearized, point).cov  # Σ = 0 leaves f^Σ alone
    np.testing.assert_allclose(noise_only, prior(paper, previous).cov, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(prior(paper, point).cov, prior(paper, previous).cov, rtol=1e-6)
    step = 1e-2
    columns = [
        (
            prior(linearized, point._replace(mean=mean + step * e)).mean
            - prior(linearized, point._replace(mean=mean - step * e)).mean
        )
        / (2 * step)
        for e in np.eye(D, dtype=np.float32)
    ]
    jacobian = np.stack([np.asarray(c) for c in columns], axis=1)
    expected = jacobian @ np.asarray(previous.cov) @ jacobian.T + np.asarray(noise_only)
    np.testing.assert_allclose(prior(linearized, previous).cov, expected, rtol=2e-3, atol=2e-4)
    assert np.all(np.diagonal(prior(linearized, previous).cov) > np.diagonal(noise_only))


@pytest.mark.parametrize("form", ["joseph", "sequential"])
def test_bi_kalman_update_forms_give_the_same_step_and_gradients(form):
    """kalman_update changes how BI's update is computed, not what: the step's belief, loss
    and the loss's gradient in every parameter agree with the default (whitened) form's
    (float64, so that the comparison is of the algebra, not of float32 rounding)."""
    rng = np.random.default_rng(8)
    joint = make_agent(make_config({"method": "bi"}), D, A)
    sequential = make_agent(make_config({"method": "bi", "kalman_update": form}), D, A)
    with jax.enable_x64(True):
        params = joint.init(jax.random.PRNGKey(3))
        params = jax.tree.map(
            lambda x: (x + 0.3 * jax.random.normal(jax.random.PRNGKey(6), x.shape)).astype(jnp.float64), params
        )
        noise_var = jnp.full((D,), 0.05, jnp.float64)
        root = rng.normal(size=(D, D)) * 0.5
        previous = Belief(jnp.asarray(rng.normal(size=D)), jnp.asarray(root @ root.T))
        seen = step_input(rng.normal(size=D), [1, 0, 1, 1], False, prev_action=jnp.asarray([0.3, -0.7]))
        seen = seen._replace(obs=seen.obs.astype(jnp.float64))

        def run(agent, params):
            state, out = agent.step(params, previous, seen, noise_var)
            return out.imputation.loss, state

        (loss_j, state_j), grad_j = jax.value_and_grad(lambda p: run(joint, p), has_aux=True)(params)
        (loss_s, state_s), grad_s = jax.value_and_grad(lambda p: run(sequential, p), has_aux=True)(params)
    assert loss_s.dtype == jnp.float64
    np.testing.assert_allclose(loss_s, loss_j, rtol=1e-10)
    np.testing.assert_allclose(state_s.mean, state_j.mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(state_s.cov, state_j.cov, rtol=1e-9, atol=1e-12)
    leaves_j, leaves_s = jax.tree.leaves(grad_j), jax.tree.leaves(grad_s)
    assert any(float(jnp.max(jnp.abs(g))) > 1e-3 for g in leaves_j)  # the loss reaches the parameters
    for g_s, g_j in zip(leaves_s, leaves_j, strict=True):
        np.testing.assert_allclose(g_s, g_j, rtol=1e-8, atol=1e-11)


def test_bi_noise_floor_is_the_filters_least_observation_noise():
    """``noise_floor`` f: the filter assumes Σε = diag(max(σᵢ², f²)), so exact observations
    (σ = 0) are filtered as if their noise were f, and a larger σ is kept; 0 changes nothing."""
    floored = make_agent(make_config({"method": "bi", "noise_floor": 0.01}), D, A)
    plain = make_agent(make_config({"method": "bi"}), D, A)
    params = plain.init(jax.random.PRNGKey(3))
    carried = Belief(mean=jnp.array([0.3, -0.2, 0.1, 0.0]), cov=jnp.eye(D) * 0.1)
    seen = step_input(np.array([1.0, -1.0, 0.5, 0.2]), np.array([1, 1, 0, 1]), False)
    noise = jnp.array([0.0, 1e-6, 4e-4, 1e-2])
    got = floored.step(params, carried, seen, noise)
    want = plain.step(params, carried, seen, jnp.array([1e-4, 1e-4, 4e-4, 1e-2]))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    exact = plain.step(params, carried, seen, jnp.zeros(D))[0]
    np.testing.assert_allclose(exact.mean[np.array([0, 1, 3])], [1.0, -1.0, 0.2], atol=1e-5)
    assert float(jnp.abs(got[0].mean - exact.mean).max()) > 1e-4  # the floor is felt


def test_bi_min_variance_lifts_every_eigenvalue_of_the_predicted_covariance():
    """``min_variance`` v: f^Σ = GGᵀ + v·I, so the prior's smallest eigenvalue is at least v
    (G's diagonal floor alone bounds none); 0 leaves the prior as it was, bit for bit."""
    lifted = make_agent(make_config({"method": "bi", "min_variance": 1e-4}), D, A)
    plain = make_agent(make_config({"method": "bi", "min_variance": 0.0}), D, A)
    params = plain.init(jax.random.PRNGKey(4))
    carried = Belief(mean=jnp.array([0.3, -0.2, 0.1, 0.0]), cov=jnp.eye(D) * 0.1)
    nothing = step_input(np.zeros(D), np.zeros(D), False)  # everything missing: b_t = b̃_t
    prior = plain.step(params, carried, nothing, jnp.full((D,), 1e-4))[0]
    prior_lifted = lifted.step(params, carried, nothing, jnp.full((D,), 1e-4))[0]
    # the floor enters the product ([G, √v·I][G, √v·I]ᵀ), so the sum is rounded once: float32 ulps
    np.testing.assert_allclose(prior_lifted.cov, prior.cov + 1e-4 * np.eye(D), rtol=2e-7, atol=1e-9)
    np.testing.assert_array_equal(prior_lifted.mean, prior.mean)
    assert np.linalg.eigvalsh(np.asarray(prior_lifted.cov, np.float64))[0] >= 1e-4 * (1 - 1e-3)
