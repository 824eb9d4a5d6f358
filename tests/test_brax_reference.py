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
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from brax.training import types as brax_types
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import losses as brax_losses
from brax.training.agents.ppo import networks as brax_networks

from bippo_jax import policy
from bippo_jax.config import make_config
from bippo_jax.methods import StepInput
from bippo_jax.rollout import Transition
from bippo_jax.train import Batch, make_agent, minibatch_loss

D, A, N, L = 6, 3, 8, 5  # obs dim, action dim, sequences, steps per sequence (Brax's unroll)


@pytest.fixture(scope="module")
def config():
    return make_config({"preset": "brax", "method": "ppo", "entropy_coef": 0.0})


def brax_mlp(first_layer, head):
    """Our torso + head layers as Brax's MLP variables: hidden_0 … hidden_n in order."""
    layers = [first_layer["Dense_0"]] + [head[f"Dense_{i}"] for i in range(len(head))]
    return {"params": {f"hidden_{i}": layer for i, layer in enumerate(layers)}}


def to_brax(params):
    p = params["actor_critic"]["params"]
    return brax_losses.PPONetworkParams(
        policy=brax_mlp(p["torso"], p["policy_head"]), value=brax_mlp(p["value_torso"], p["value_head"])
    )


def from_brax_grads(grads, like):
    """Brax's gradient tree back into our parameter names."""
    p = like["actor_critic"]["params"]

    def unpack(tree, n_head):
        layers = [tree["params"][f"hidden_{i}"] for i in range(n_head + 1)]
        return {"Dense_0": layers[0]}, {f"Dense_{i}": layers[i + 1] for i in range(n_head)}

    torso, policy_head = unpack(grads.policy, len(p["policy_head"]))
    value_torso, value_head = unpack(grads.value, len(p["value_head"]))
    return {"torso": torso, "policy_head": policy_head, "value_torso": value_torso, "value_head": value_head}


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
    brax_data = brax_types.Transition(
        observation=obs[:, :L],
        action=jnp.tanh(raw_action),
        reward=reward,
        discount=1.0 - termination,
        next_observation=obs[:, 1:],
        extras={
            "state_extras": {"truncation": truncation},
            "policy_extras": {
                "raw_action": raw_action,
                "log_prob": brax_net.parametric_action_distribution.log_prob(old_logits, raw_action),
                "distribution_params": old_logits,
            },
        },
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


def brax_network(config):
    """Brax's PPO networks as its trainer builds them for Ant, at our preset's shapes."""
    return brax_networks.make_ppo_networks(
        D,
        A,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(config.hidden_size,) * config.policy_layers,
        value_hidden_layer_sizes=(config.value_hidden_size,) * config.value_layers,
        activation=jax.nn.swish,
    )


def brax_loss(config, brax_net, params, norm, brax_data, key, entropy_cost=0.0):
    return brax_losses.compute_ppo_loss(
        params,
        norm,
        brax_data,
        key,
        ppo_network=brax_net,
        entropy_cost=entropy_cost,
        discounting=config.gamma,
        reward_scaling=config.reward_scaling,
        gae_lambda=config.gae_lambda,
        clipping_epsilon=config.clip_eps,
        normalize_advantage=True,
        vf_coefficient=0.5,  # Brax's train() default, as its Ant settings leave it
    )


@pytest.fixture(scope="module")
def setup(config):
    agent = make_agent(config, D, A)
    params = perturbed(agent.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    old_params = perturbed(params, jax.random.PRNGKey(2), scale=0.05)  # the behaviour policy: ratios ≠ 1
    brax_net = brax_network(config)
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
    expected = from_brax_grads(brax_grads, params)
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


def brax_update(config, brax_net, trainer, state, brax_params, brax_opt, brax_norm, optimizer):
    """One update as Brax's ``training_step`` makes it, on the rollout the trainer makes from
    ``state`` (the same function and keys): ``running_statistics.update`` on the batch's
    observations, then ``update_epochs`` passes of ``num_minibatches`` Adam steps on
    ``compute_ppo_loss``, each epoch's sequences shuffled by the trainer's permutation."""
    from bippo_jax.rollout import rollout

    _, k_rollout, k_epochs, _, _ = jax.random.split(state.key, 5)
    num_chunks = config.unroll_length // config.seq_len
    env_carry, t, _, _ = rollout(
        trainer.env,
        trainer.agent,
        state.params,
        state.norm,
        state.setting,
        state.env,
        k_rollout,
        num_chunks,
        config.seq_len,
    )

    def sequences(x):  # [T, B, ...] -> [C·B, L, ...]
        x = x.reshape((num_chunks, config.seq_len) + x.shape[1:])
        x = jnp.swapaxes(x, 1, 2)
        return x.reshape((-1, config.seq_len) + x.shape[3:])

    flat = lambda x: x.reshape((config.unroll_length,) + x.shape[2:])  # noqa: E731  [C, L, B] -> [T, B]
    obs = flat(t.raw_clean)
    following = jnp.concatenate([obs[1:], env_carry.raw_clean[None]])  # s_{t+1}, after an auto-reset its start
    old_logits = brax_net.policy_network.apply(brax_norm, brax_params.policy, obs)  # the rollout's policy
    u = flat(t.action)
    truncation = flat(t.truncation)
    data = brax_types.Transition(
        observation=sequences(obs),
        action=sequences(jnp.tanh(u)),
        reward=sequences(flat(t.env_reward)),
        discount=sequences(1.0 - flat(t.termination)),
        next_observation=sequences(following),
        extras={
            "state_extras": {"truncation": sequences(truncation)},
            "policy_extras": {
                "raw_action": sequences(u),
                "log_prob": sequences(brax_net.parametric_action_distribution.log_prob(old_logits, u)),
                "distribution_params": sequences(old_logits),
            },
        },
    )
    brax_norm = running_statistics.update(brax_norm, obs.reshape(-1, D_ENV))
    grad = jax.grad(lambda p, mb, k: brax_loss(config, brax_net, p, brax_norm, mb, k)[0])
    for epoch_key in jax.random.split(k_epochs, config.update_epochs):
        k_permutation, k_minibatches = jax.random.split(epoch_key)
        permutation = jax.random.permutation(k_permutation, config.num_sequences)
        size = config.num_sequences // config.num_minibatches
        for i, key in enumerate(jax.random.split(k_minibatches, config.num_minibatches)):
            rows = permutation[i * size : (i + 1) * size]
            minibatch = jax.tree.map(lambda x, rows=rows: x[rows], data)
            updates, brax_opt = optimizer.update(grad(brax_params, minibatch, key), brax_opt, brax_params)
            brax_params = optax.apply_updates(brax_params, updates)
    return brax_params, brax_opt, brax_norm


D_ENV = 4  # inverted_pendulum's observation


def assert_same_steps(brax_params, ours, start, what):
    """Per leaf, our parameter step equals Brax's: 99.9% of the entries within 1e-4 of the
    leaf's largest step, every entry within 1e-2. The tail is Adam's: an entry whose gradient
    is near zero moves by lr·m/(√v + ε), a ratio of two tiny numbers that float rounding of
    the gradient (another order of summation) shifts by more than it shifts the gradient
    (seen: ≤ 4 of 65,536 entries of a value kernel, up to 3.9e-3)."""
    for (path, a), b, s0 in zip(
        jax.tree_util.tree_leaves_with_path(brax_params), jax.tree.leaves(ours), jax.tree.leaves(start), strict=True
    ):
        name = f"{what} {jax.tree_util.keystr(path)}"
        moved = float(jnp.abs(a - s0).max())
        assert moved > 0, name
        off = np.abs(np.asarray(b - a)) / moved
        assert float(np.quantile(off, 0.999)) <= 1e-4, (name, float(np.quantile(off, 0.999)))
        assert float(off.max()) <= 1e-2, (name, float(off.max()))


def brax_setup(config):
    from bippo_jax.train import make_trainer

    trainer = make_trainer(config)
    assert trainer.agent.obs_dim == D_ENV
    brax_net = brax_networks.make_ppo_networks(
        D_ENV,
        trainer.agent.action_dim,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(config.hidden_size,) * config.policy_layers,
        value_hidden_layer_sizes=(config.value_hidden_size,) * config.value_layers,
        activation=jax.nn.swish,
    )
    optimizer = optax.adam(config.learning_rate, eps=config.adam_eps)  # Brax's optimizer, unclipped
    state = trainer.init(jax.random.PRNGKey(0))
    start = to_brax(state.params)
    brax_state = (
        start,
        optimizer.init(start),
        running_statistics.init_state(specs.Array((D_ENV,), jnp.dtype("float32"))),
    )
    update = jax.jit(functools.partial(brax_update, config, brax_net, trainer, optimizer=optimizer))
    return trainer, state, start, brax_state, update


@pytest.mark.slow
def test_three_updates_equal_an_update_assembled_from_brax_functions():
    """The oracle's trainer under ``preset=brax`` and Brax's update, from the same parameters
    and rollouts: after one and after three chained updates, the same parameter step per
    leaf and the same normalizer."""
    from bippo_jax import normalization

    config = make_config(UPDATE_KEYS)
    trainer, state, start, brax_state, update = brax_setup(config)
    step = jax.jit(lambda s: trainer.run(s, 1)[0])
    for n in range(3):
        brax_state = update(state, *brax_state)
        state = step(state)
        if n in (0, 2):
            assert_same_steps(brax_state[0], to_brax(state.params), start, f"update {n + 1}")
            np.testing.assert_allclose(state.norm.mean, brax_state[2].mean, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(normalization.std(state.norm), brax_state[2].std, rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("change", [dict(normalize_before_update=False), dict(advantage_estimator="gae")])
def test_the_update_comparison_has_teeth(change):
    """One of Brax's choices undone in our trainer only: the steps no longer agree."""
    config = make_config(UPDATE_KEYS)
    trainer, state, start, brax_state, _ = brax_setup(dataclasses.replace(config, **change))
    _, _, _, _, brax_step = brax_setup(config)
    brax_params = brax_step(state, *brax_state)[0]
    with pytest.raises(AssertionError):
        assert_same_steps(brax_params, to_brax(trainer.run(state, 1)[0].params), start, str(change))
