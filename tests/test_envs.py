"""The kinematic reset (``envs.kinematic_init``) against Brax's full ``mjx.forward`` reset.

Checked on tasks whose observations read each part of the state that reset computes: Ant
(q, qd; contacts from the first step on, so the constraint solver's warm start matters),
Hopper (the torso frame x) and Reacher (x and the link velocities xd).
"""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bippo_jax import envs
from tests.jaxprs import equations

NUM_ENVS = 3
NUM_STEPS = 4


@pytest.fixture(scope="module", params=["ant", "hopper", "reacher"])
def resets_and_steps(request):
    """Both resets of the same keys, then NUM_STEPS steps of each under the same actions."""
    name = request.param
    kinematic = envs.make_env(name, episode_length=1000)
    full = envs.make_env(name, episode_length=1000, kinematic_reset=False)
    assert kinematic is not full
    keys = jax.random.split(jax.random.key(0), NUM_ENVS)
    keys = jax.random.key_data(keys)
    actions = jax.random.uniform(jax.random.key(1), (NUM_STEPS, NUM_ENVS, kinematic.action_size), minval=-1, maxval=1)

    @jax.jit
    def run(keys, actions):
        first_kinematic, first_full = kinematic.reset(keys), full.reset(keys)
        # One batch of both, so the step compiles once; the step is the same code in both envs.
        both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first_kinematic, first_full)

        def step(state, action):
            state = kinematic.step(state, jnp.concatenate([action, action]))
            return state, (state.obs, state.reward, state.done)

        _, trajectory = jax.lax.scan(step, both, actions)
        return first_kinematic, first_full, trajectory

    return name, run(keys, actions)


def test_reset_observations_match_brax_full_reset(resets_and_steps):
    _, (first_kinematic, first_full, _) = resets_and_steps
    np.testing.assert_allclose(first_kinematic.obs, first_full.obs, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(first_kinematic.reward, first_full.reward)
    for key in first_full.metrics:
        np.testing.assert_array_equal(first_kinematic.metrics[key], first_full.metrics[key], err_msg=key)
    # The fields a step reads before recomputing everything else.
    for field in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time"):
        np.testing.assert_array_equal(
            getattr(first_kinematic.pipeline_state, field), getattr(first_full.pipeline_state, field), err_msg=field
        )


def test_steps_after_a_kinematic_reset_match_brax_full_reset(resets_and_steps):
    name, (_, _, (obs, reward, done)) = resets_and_steps
    for label, values in (("obs", obs), ("reward", reward), ("done", done)):
        kinematic, full = values[:, :NUM_ENVS], values[:, NUM_ENVS:]
        assert np.all(np.isfinite(full)), (name, label)
        np.testing.assert_allclose(kinematic, full, rtol=1e-5, atol=1e-5, err_msg=f"{name} {label}")


def test_the_kinematic_reset_is_a_smaller_program():
    """What the kinematic reset is for: no constraint solver (its iterations are a scan), and
    fewer equations (Ant: 4,507 against 8,475 in mujoco-mjx 3.17)."""
    keys = jax.ShapeDtypeStruct((2, 2), jnp.uint32)

    def primitives(env):
        return collections.Counter(eqn.primitive.name for eqn in equations(jax.make_jaxpr(env.reset)(keys).jaxpr))

    kinematic, full = primitives(envs.make_env("ant")), primitives(envs.make_env("ant", kinematic_reset=False))
    assert full["scan"] >= 1 and kinematic["scan"] == 0
    assert sum(kinematic.values()) < 0.6 * sum(full.values())


def test_other_backends_keep_brax_reset():
    assert envs.make_env("inverted_pendulum", "spring").unwrapped._pipeline is not envs.KINEMATIC_RESET_PIPELINE


def test_mjx_envs_use_the_kinematic_reset_unless_asked():
    assert envs.make_env("ant").unwrapped._pipeline is envs.KINEMATIC_RESET_PIPELINE
    assert envs.make_env("ant", kinematic_reset=False).unwrapped._pipeline is not envs.KINEMATIC_RESET_PIPELINE


@pytest.mark.parametrize("kinematic_reset", [True, False])
def test_the_config_chooses_the_reset(kinematic_reset):
    from bippo_jax.config import make_config
    from bippo_jax.train import make_trainer

    trainer = make_trainer(make_config({"env": "inverted_pendulum", "kinematic_reset": kinematic_reset}))
    assert (trainer.env.unwrapped._pipeline is envs.KINEMATIC_RESET_PIPELINE) == kinematic_reset
