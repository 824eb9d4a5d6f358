"""The rollout hands each mechanism the previous mask and the episode starts (cheap env, no MJX)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from bippo_jax import corruption, normalization
from bippo_jax.config import make_config
from bippo_jax.rollout import Corruption, env_step, reset
from bippo_jax.train import make_agent

D, A, B, EPISODE = 5, 2, 64, 7


@struct.dataclass
class State:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict


class Clock:
    """Observes a constant; every episode ends after EPISODE steps and resets itself (as
    Brax's auto-reset wrapper does): the cheapest env with Brax's State fields."""

    action_size = A

    def reset(self, keys):
        zeros = jnp.zeros((keys.shape[0],))
        return State(jnp.ones((keys.shape[0], D)), zeros, zeros, {"truncation": zeros, "steps": zeros})

    def step(self, state, action):
        steps = state.info["steps"] + 1
        done = (steps >= EPISODE).astype(jnp.float32)
        info = {"truncation": done, "steps": jnp.where(done > 0, 0.0, steps)}
        return State(state.obs, jnp.zeros_like(done), done, info)


def rollout_masks(mechanism, eta, burst_length=None, steps=6 * EPISODE):
    """(masks [steps + 1, B, D], is_first [steps + 1, B]) as the agent saw them."""
    config = make_config({"method": "zero"})
    agent = make_agent(config, D, A)
    params = agent.init(jax.random.PRNGKey(0))
    setting = Corruption(
        eta=jnp.float32(eta),
        sigma=jnp.float32(1.0),
        mar=corruption.init_mar_coefficients(jax.random.PRNGKey(1), D, A),
        burst_length=None if burst_length is None else jnp.float32(burst_length),
        mechanism=mechanism,
    )
    env, norm = Clock(), normalization.init_stats(D)

    def run(key):
        k_reset, k_steps = jax.random.split(key)
        carry = reset(env, agent, params, k_reset, B, setting)

        def step(carry, k):
            carry, _ = env_step(env, agent, params, norm, setting, carry, k)
            return carry, (carry.mask, carry.is_first)

        _, (masks, firsts) = jax.lax.scan(step, carry, jax.random.split(k_steps, steps))
        return jnp.concatenate([carry.mask[None], masks]), jnp.concatenate([carry.is_first[None], firsts])

    masks, firsts = jax.jit(run)(jax.random.PRNGKey(2))
    return np.asarray(masks), np.asarray(firsts)


@pytest.fixture(scope="module")
def dead():
    return rollout_masks("dead", 0.4)


def test_episodes_start_where_the_env_resets(dead):
    _, firsts = dead
    np.testing.assert_array_equal(np.flatnonzero(firsts[:, 0]), np.arange(0, 6 * EPISODE + 1, EPISODE))


def test_a_dead_sensor_stays_dead_until_the_episode_ends_and_is_redrawn_after(dead):
    masks, firsts = dead
    np.testing.assert_array_equal(firsts, np.broadcast_to(firsts[:, :1], firsts.shape))  # all envs alike
    starts = np.flatnonzero(firsts[:, 0])
    for begin, end in zip(starts[:-1], starts[1:], strict=True):
        np.testing.assert_array_equal(masks[begin:end], np.broadcast_to(masks[begin], masks[begin:end].shape))
    first_masks = masks[starts]
    assert (first_masks[1:] != first_masks[:-1]).mean() > 0.3  # redrawn: 2·η·(1−η) = 0.48 expected
    np.testing.assert_allclose(1 - first_masks.mean(), 0.4, atol=0.05)


def test_a_burst_sensor_keeps_its_state_between_redraws():
    masks, firsts = rollout_masks("burst", 0.4, burst_length=10.0)
    later = ~firsts[1:]
    changed = masks[1:] != masks[:-1]
    # a change needs a redraw (1/L) that lands on the other state: 2·η·(1−η)/L = 0.048 per step
    np.testing.assert_allclose(changed[later].mean(), 0.048, atol=0.015)
    mcar_masks, _ = rollout_masks("mcar", 0.4)
    assert (mcar_masks[1:] != mcar_masks[:-1])[later].mean() > 0.4  # MCAR: 0.48
