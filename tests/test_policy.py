"""The action distributions: env actions, and the tanh-Gaussian entropy against Monte Carlo."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import policy
from bippo_jax.config import make_config
from bippo_jax.train import make_agent


def test_env_action_clips_or_squashes():
    u = jnp.array([-3.0, -0.5, 0.0, 0.5, 3.0])
    np.testing.assert_array_equal(policy.env_action("gaussian", u), [-1.0, -0.5, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(policy.env_action("tanh_gaussian", u), np.tanh(np.asarray(u)), rtol=1e-6)


def test_tanh_gaussian_entropy_is_that_of_the_squashed_action():
    """H[tanh u] = H[u] + E[Σ log(1 − tanh² u)]: one-draw estimates average to the exact value,
    computed here by quadrature of the change of variables in float64."""
    loc, log_std = jnp.array([0.3, -1.2]), jnp.log(jnp.array([0.5, 1.5]))
    keys = jax.random.split(jax.random.PRNGKey(0), 200_000)
    estimates = jax.vmap(lambda k: policy.entropy("tanh_gaussian", loc, log_std, k))(keys)
    grid = np.linspace(-12, 12, 200_001)
    exact = 0.0
    for mu, sd in zip(np.asarray(loc, np.float64), np.exp(np.asarray(log_std, np.float64)), strict=True):
        density = np.exp(-0.5 * ((grid - mu) / sd) ** 2) / (sd * np.sqrt(2 * np.pi))
        gaussian_entropy = 0.5 * np.log(2 * np.pi * np.e * sd**2)
        exact += gaussian_entropy + np.trapezoid(density * np.log1p(-(np.tanh(grid) ** 2) + 1e-300), grid)
    np.testing.assert_allclose(float(estimates.mean()), exact, atol=0.01)
    # the Gaussian policy's entropy is the closed form
    gaussian = policy.entropy("gaussian", loc, log_std, keys[0])
    np.testing.assert_allclose(float(gaussian), np.sum(0.5 * np.log(2 * np.pi * np.e) + np.asarray(log_std)), rtol=1e-6)


def test_tanh_gaussian_policy_has_a_state_dependent_scale():
    agent = make_agent(make_config({"method": "ppo", "policy": "tanh_gaussian"}), 4, 2)
    params = agent.init(jax.random.PRNGKey(0))
    assert "log_std" not in params["actor_critic"]["params"]
    ac = agent.actor_critic
    _, log_std_a, _ = ac.apply(params["actor_critic"], jnp.zeros(4), jnp.zeros(0))
    _, log_std_b, _ = ac.apply(params["actor_critic"], jnp.full(4, 3.0), jnp.zeros(0))
    assert not np.allclose(log_std_a, log_std_b)
    # σ = softplus(ρ) + 0.001: floored at 0.001 whatever ρ (to float32 rounding)
    std = np.exp(np.asarray(policy.log_std_from_raw(jnp.array([-50.0, 0.0, 50.0]))))
    np.testing.assert_allclose(std, [1e-3, np.log(2.0) + 1e-3, 50.0 + 1e-3], rtol=1e-5)
