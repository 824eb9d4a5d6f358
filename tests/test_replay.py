"""``Agent.replay`` (the update's parallel re-run of a stored sequence) equals ``Agent.unroll``.

For every method the outputs and the gradient of a loss on them must match the sequential
unroll: the parallel form is only allowed where no gradient flows along the sequence. A
random sequence with episode starts inside it and random masks, random loss weights.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.measure import parse_method
from bippo_jax.agent import Agent
from bippo_jax.config import make_config
from bippo_jax.methods import StepInput
from bippo_jax.train import make_agent

D, A, T = 5, 2, 7
NOISE_VAR = jnp.full((D,), 0.05)
METHODS = [
    "ppo",
    "zero",
    "fa",
    "ei",
    "bi",
    "bi:predict_covariance=linearized",
    "bi:kalman_update=sequential",
    "bmi",
    "dr",
    "adr",
]


def sequence(seed=0) -> StepInput:
    rng = np.random.default_rng(seed)
    mask = rng.random((T, D)) < 0.6
    return StepInput(
        obs=jnp.asarray(rng.normal(size=(T, D)) * mask, jnp.float32),
        mask=jnp.asarray(mask),
        clean_obs=jnp.asarray(rng.normal(size=(T, D)), jnp.float32),
        prev_action=jnp.asarray(rng.uniform(-1, 1, size=(T, A)), jnp.float32),
        is_first=jnp.asarray([False, False, False, True, False, False, False]),  # an episode starts mid-sequence
        key=jax.random.split(jax.random.PRNGKey(seed), T),
    )


def make(spec: str) -> Agent:
    """``method`` or ``method:key=value``, the benchmark's method specs."""
    method, overrides = parse_method(spec)
    return make_agent(make_config({"method": method, "lstm_size": 8, "num_imputations": 3} | overrides), D, A)


def perturbed(params, seed=3):
    """Away from the initialization (zero biases, N(0, I) initial belief): every term moves."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    moved = [x + 0.1 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    return jax.tree.unflatten(tree, moved)


def loss_of(run, agent: Agent, inputs: StepInput):
    weights = jax.random.normal(jax.random.PRNGKey(7), (4, T))

    def loss(params, start):
        _, out = run(params, start, inputs, NOISE_VAR)  # the final state: values only (see replay)
        terms = [out.loc.sum(-1), out.log_std.sum(-1), out.value, out.imputation.loss]
        return sum(jnp.sum(w * t) for w, t in zip(weights, terms, strict=True))

    return loss


def start_state(agent: Agent, params, seed=1):
    """A carried state as the rollout would store it: not the initial one."""
    state = agent.initial_state(params)
    _, before = agent.states_before(params, state, sequence(seed), NOISE_VAR)
    return jax.tree.map(lambda x: x[-1], before) if jax.tree.leaves(state) else state


def assert_same_values_and_gradients(reference, run, agent: Agent, params, start, inputs: StepInput):
    """``run`` gives ``reference``'s outputs (and final state) and the same gradient of a loss
    on them, leaf by leaf; the reference's gradient is not zero."""
    expected = jax.jit(reference)(params, start, inputs, NOISE_VAR)
    got = jax.jit(run)(params, start, inputs, NOISE_VAR)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * float(jnp.abs(a).max(initial=0.0)) + 1e-7)
    grad_ref = jax.jit(jax.grad(loss_of(reference, agent, inputs)))(params, start)
    grad = jax.jit(jax.grad(loss_of(run, agent, inputs)))(params, start)
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grad_ref)) > 0
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(grad_ref), jax.tree.leaves(grad), strict=True):
        # float32 sums in another order: an absolute tolerance at the leaf's own scale
        scale = float(jnp.abs(a).max(initial=0.0))
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-5 * scale + 1e-7, err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("method", METHODS)
def test_replay_matches_unroll_in_values_and_gradients(method):
    agent = make(method)
    params = perturbed(agent.init(jax.random.PRNGKey(0)))
    assert_same_values_and_gradients(agent.unroll, agent.replay, agent, params, start_state(agent, params), sequence())


def step_by_step(agent: Agent):
    """The reference both are held to: ``agent.step`` (the rollout's one step) in a Python loop."""

    def run(params, state, inputs: StepInput, noise_var):
        outs = []
        for t in range(T):
            state, out = agent.step(params, state, jax.tree.map(lambda x, t=t: x[t], inputs), noise_var)
            outs.append(out)
        return state, jax.tree.map(lambda *xs: jnp.stack(xs), *outs)

    return run


@pytest.mark.parametrize("method", ["ppo", "bi", "bmi", "dr", "adr"])
def test_unroll_matches_acting_step_by_step(method):
    """``unroll`` scans the imputer and runs the heads after it: the same values and gradients
    as acting one step at a time, scanned or fully unrolled."""
    agent = make(method)
    params = perturbed(agent.init(jax.random.PRNGKey(0)))
    start = start_state(agent, params)
    for unroll in (1, True):
        run = lambda p, s, x, v, unroll=unroll: agent.unroll(p, s, x, v, unroll=unroll)  # noqa: E731
        assert_same_values_and_gradients(step_by_step(agent), run, agent, params, start, sequence())


def test_replay_in_parallel_would_be_wrong_for_a_state_trained_through_time():
    """The check above has teeth: run the LSTM's sequence in parallel and its gradient differs."""
    agent = make("dr")
    wrong = dataclasses.replace(agent, imputer=dataclasses.replace(agent.imputer, trains_through_state=False))
    params = perturbed(agent.init(jax.random.PRNGKey(0)))
    start = start_state(agent, params)
    inputs = sequence()
    grad_u = jax.grad(loss_of(agent.unroll, agent, inputs))(params, start)
    grad_w = jax.grad(loss_of(wrong.replay, wrong, inputs))(params, start)
    lstm_u = jax.tree.leaves(grad_u["imputer"])
    lstm_w = jax.tree.leaves(grad_w["imputer"])
    assert max(float(jnp.abs(a - b).max()) for a, b in zip(lstm_u, lstm_w, strict=True)) > 1e-4


@pytest.mark.parametrize("method", ["dr", "adr"])
def test_lstm_unroll_changes_the_loop_not_the_values(method):
    """``lstm_unroll`` (the update's LSTM loop, ``lax.scan``'s ``unroll``): replay with 3 steps
    an iteration (T = 7: a remainder too) and fully unrolled give what one step an iteration gives."""
    agent = make(method)
    params = perturbed(agent.init(jax.random.PRNGKey(0)))
    start = start_state(agent, params)
    for unroll in (3, T):
        unrolled = make(f"{method}:lstm_unroll={unroll}")
        assert unrolled.sequence_unroll == unroll
        assert_same_values_and_gradients(agent.replay, unrolled.replay, agent, params, start, sequence())
