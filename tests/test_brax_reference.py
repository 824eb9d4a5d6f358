"""Our PPO under ``preset=brax`` against Brax's own functions: the loss against
``compute_ppo_loss``, and whole updates against one assembled from ``compute_ppo_loss``,
``running_statistics.update`` and ``optax.adam`` as Brax's ``training_step`` runs them.

One minibatch of sequences (random observations, actions, rewards, terminations and time
limits inside them), the oracle's networks at random parameters, and Brax's PPO networks
built by Brax's ``make_ppo_networks`` holding the very same weights. Brax's loss computes
GAE inside each sequence from its own bootstrap V, as ``recompute_advantages=minibatch``
does; the two must give the same loss, the same terms and the same gradient per leaf. The
entropy estimate draws noise, and the two programs lay their draws out differently ([N, L]
against Brax's time-major [L, N]), so it is held to Brax's ``entropy`` on its own, from the
same key on the same layout, and the loss is compared with the bonus off.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics, specs

from benchmarks.brax_parity import Parity, brax_loss, brax_network, brax_transition, from_brax, to_brax
from bippo_jax import policy
from bippo_jax.config import make_config
from bippo_jax.methods import StepInput
from bippo_jax.rollout import Transition
from bippo_jax.train import Batch, make_agent, minibatch_loss

D, A, N, L = 6, 3, 8, 5  # obs dim, action dim, sequences, steps per sequence (Brax's unroll)


@pytest.fixture(scope="module")
def config():
    return make_config({"preset": "brax", "method": "ppo", "entropy_coef": 0.0})


def perturbed(tree, key, scale=0.1):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(
        treedef, [x + scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    )


def data(config, agent, old_params, brax_net, seed=0):
    """The same minibatch in both programs' layouts, behaviour log-probs from ``old_params``."""
    rng = np.random.default_rng(seed)
    obs = jnp.asarray(rng.normal(size=(N, L + 1, D)), jnp.float32)  # step L: after each sequence
    raw_action = jnp.asarray(rng.normal(size=(N, L, A)), jnp.float32)
    reward = jnp.asarray(rng.normal(size=(N, L)), jnp.float32)
    termination = jnp.asarray(rng.random((N, L)) < 0.1, jnp.float32)
    truncation = jnp.asarray((rng.random((N, L)) < 0.1) * (1 - termination), jnp.float32)
    norm = running_statistics.init_state(specs.Array((D,), jnp.dtype("float32")))  # mean 0, std 1: identity

    old_logits = brax_net.policy_network.apply(norm, to_brax(old_params).policy, obs[:, :L])
    brax_data = brax_transition(
        brax_net, old_logits, obs[:, :L], obs[:, 1:], raw_action, reward, termination, truncation
    )

    def step_input(o):
        shape = o.shape[:-1]
        return StepInput(
            obs=o,
            mask=jnp.ones(o.shape, bool),
            clean_obs=o,
            prev_action=jnp.zeros(shape + (A,)),
            is_first=jnp.zeros(shape, bool),
            key=jnp.zeros(shape + (2,), jnp.uint32),
        )

    inp = step_input(obs[:, :L])
    old = jax.vmap(jax.vmap(agent.step, in_axes=(None, None, 0, None)), in_axes=(None, None, 0, None))(
        old_params, agent.initial_state(old_params), inp, jnp.zeros((D,))
    )[1]
    zeros = jnp.zeros((N, L))
    transitions = Transition(
        inp=inp,
        raw_obs=obs[:, :L],
        raw_clean=obs[:, :L],
        action=raw_action,
        log_prob=policy.distribution(old.loc, old.log_std).log_prob(raw_action),
        value=old.value,
        env_reward=reward,
        termination=termination,
        truncation=truncation,
        imputation_sq_error=zeros,
        belief_fallback=zeros,
    )
    ours = Batch(
        transitions=transitions,
        start_state=jax.vmap(lambda _: agent.initial_state(old_params))(jnp.arange(N)),
        advantages=zeros,
        targets=zeros,
        rewards=reward * config.reward_scaling,
        next_inp=step_input(obs[:, L]),
    )
    return ours, brax_data, norm


@pytest.fixture(scope="module")
def setup(config):
    agent = make_agent(config, D, A)
    params = perturbed(agent.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    old_params = perturbed(params, jax.random.PRNGKey(2), scale=0.05)  # the behaviour policy: ratios ≠ 1
    brax_net = brax_network(config, D, A)
    ours, brax_data, norm = data(config, agent, old_params, brax_net)
    return agent, params, brax_net, ours, brax_data, norm


def test_brax_networks_hold_our_weights(config, setup):
    """The mapping is whole: Brax's initializer gives the same tree of shapes."""
    agent, params, brax_net, *_ = setup
    brax_shapes = jax.tree.map(
        jnp.shape,
        (brax_net.policy_network.init(jax.random.PRNGKey(0)), brax_net.value_network.init(jax.random.PRNGKey(0))),
    )
    mapped = to_brax(params)
    assert jax.tree.map(jnp.shape, (mapped.policy, mapped.value)) == brax_shapes


def test_loss_and_gradients_equal_brax_compute_ppo_loss(config, setup):
    agent, params, brax_net, ours, brax_data, norm = setup
    key = jax.random.PRNGKey(3)

    def our_loss(p):
        terms, metrics = minibatch_loss(agent, config, p, ours, jnp.zeros((D,)), key)
        return jnp.sum(terms), metrics

    (total, metrics), grads = jax.jit(jax.value_and_grad(our_loss, has_aux=True))(params)
    (brax_total, brax_metrics), brax_grads = jax.jit(
        jax.value_and_grad(lambda p: brax_loss(config, brax_net, p, norm, brax_data, key), has_aux=True)
    )(to_brax(params))

    assert float(brax_metrics["policy_loss"]) != 0.0 and float(brax_metrics["v_loss"]) > 0.0
    np.testing.assert_allclose(-metrics["policy_objective"], brax_metrics["policy_loss"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(config.value_coef * metrics["value_loss"], brax_metrics["v_loss"], rtol=1e-5)
    np.testing.assert_allclose(total, brax_total, rtol=1e-5)
    expected = from_brax(brax_grads, params)
    ours_grads = grads["actor_critic"]["params"]
    assert set(ours_grads) == set(expected)
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(expected),
        jax.tree.leaves({k: ours_grads[k] for k in expected}),
        strict=True,
    ):
        scale = float(jnp.abs(a).max())
        assert scale > 0, jax.tree_util.keystr(path)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * scale, err_msg=jax.tree_util.keystr(path))


def test_the_comparison_has_teeth(config, setup):
    """Brax's value weight is ½·½: our loss with λv = 1 (the paper's) no longer equals it."""
    agent, params, brax_net, ours, brax_data, norm = setup
    key = jax.random.PRNGKey(3)
    paper_weight = dataclasses.replace(config, value_coef=1.0)
    terms, _ = minibatch_loss(agent, paper_weight, params, ours, jnp.zeros((D,)), key)
    brax_total, _ = brax_loss(config, brax_net, to_brax(params), norm, brax_data, key)
    assert abs(float(jnp.sum(terms)) - float(brax_total)) > 1e-3


def test_entropy_estimate_equals_brax(config, setup):
    """The tanh policy's entropy bonus: ours from the same key on Brax's time-major layout."""
    _, params, brax_net, _, brax_data, norm = setup
    logits = brax_net.policy_network.apply(norm, to_brax(params).policy, jnp.swapaxes(brax_data.observation, 0, 1))
    key = jax.random.PRNGKey(4)
    brax_entropy = brax_net.parametric_action_distribution.entropy(logits, key)
    loc, log_std = logits[..., :A], policy.log_std_from_raw(logits[..., A:])
    ours = policy.entropy("tanh_gaussian", loc, log_std, key)
    np.testing.assert_allclose(ours, brax_entropy, rtol=1e-5, atol=1e-5)


# ---- whole updates: the trainer's run() against one assembled from Brax's own functions ----

UPDATE_KEYS = dict(
    preset="brax",
    env="inverted_pendulum",
    method="ppo",
    num_envs=4,
    unroll_length=10,  # two 5-step sequences per env and update
    num_minibatches=2,
    update_epochs=2,
    entropy_coef=0.0,  # its draws are laid out differently (see the module docstring)
    eval_every=0,
    log_every=1,
    total_steps=120,  # 3 updates
)


def assert_same_steps(parity: Parity, what: str):
    """Per leaf, our parameter step equals Brax's: 99.9% of the entries within 1e-4 of the
    leaf's largest step, every entry within 1e-2. The tail is Adam's: an entry whose gradient
    is near zero moves by lr·m/(√v + ε), a ratio of two tiny numbers that float rounding of
    the gradient (another order of summation) shifts by more than it shifts the gradient
    (seen: ≤ 4 of 65,536 entries of a value kernel, up to 3.9e-3)."""
    for name, off in parity.disagreement().items():
        assert off["step"] > 0, (what, name)
        assert off["q999"] <= 1e-4 and off["max"] <= 1e-2, (what, name, off)


@pytest.mark.slow
def test_three_updates_equal_an_update_assembled_from_brax_functions():
    """The oracle's trainer under ``preset=brax`` and Brax's update, from the same parameters
    and rollouts: after one and after three chained updates, the same parameter step per
    leaf and the same normalizer."""
    parity = Parity(make_config(UPDATE_KEYS))
    for n in range(3):
        parity.step()
        if n in (0, 2):
            assert_same_steps(parity, f"update {n + 1}")
            off = parity.normalizer_disagreement()
            assert off["mean_max_abs"] <= 1e-5 and off["std_max_rel"] <= 1e-5, off


@pytest.mark.slow
@pytest.mark.parametrize("change", [dict(normalize_before_update=False), dict(advantage_estimator="gae")])
def test_the_update_comparison_has_teeth(change):
    """One of Brax's choices undone in our trainer only: the steps no longer agree."""
    config = make_config(UPDATE_KEYS)
    ours, brax = Parity(dataclasses.replace(config, **change)), Parity(config)
    ours.brax = brax.brax_step(ours.state)
    ours.state = ours.our_step(ours.state)
    with pytest.raises(AssertionError):
        assert_same_steps(ours, str(change))


def test_network_products_ask_for_the_precision_brax_asks_for(config, setup):
    """On a GPU a float32 product runs as TF32 unless it asks for more: if ours and Brax's
    asked differently, that alone could separate the programs there. Both ask for the
    default in every product of the loss and its gradient (the belief filter, which asks
    for HIGHEST, is not in the oracle)."""
    from tests.jaxprs import equations

    agent, params, brax_net, ours, brax_data, norm = setup
    key = jax.random.PRNGKey(3)
    our_jaxpr = jax.make_jaxpr(
        jax.grad(lambda p: jnp.sum(minibatch_loss(agent, config, p, ours, jnp.zeros((D,)), key)[0]))
    )
    brax_jaxpr = jax.make_jaxpr(jax.grad(lambda p: brax_loss(config, brax_net, p, norm, brax_data, key)[0]))

    def precisions(closed):
        return {str(e.params["precision"]) for e in equations(closed.jaxpr) if e.primitive.name == "dot_general"}

    assert precisions(our_jaxpr(params)) == precisions(brax_jaxpr(to_brax(params))) == {"None"}
