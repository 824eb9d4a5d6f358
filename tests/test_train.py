"""End to end: a tiny BI-PPO run on inverted_pendulum (MJX) learns; vmap over seeds and η works.

One compiled program serves every test here (module fixture): two runs at once, vmapped
over (seed, η), with the paper's MAR mechanism.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bippo_jax.config import make_config
from bippo_jax.train import make_train, metric_names
from tests.jaxprs import equations

ETAS = (0.0, 0.3)
NUM_UPDATES = 30
# A run too short to learn, for the tests of compiled signatures (cheap to compile).
TINY = make_config(
    dict(
        env="inverted_pendulum", method="bi", eta=0.3, sigma=1.0, total_steps=256, num_envs=8,
        unroll_length=32, seq_len=16, num_minibatches=2, update_epochs=1, eval_every=0,
    )
)  # fmt: skip


@pytest.fixture(scope="module")
def config():
    return make_config(
        dict(
            env="inverted_pendulum",
            method="bi",
            mechanism="mar",
            total_steps=NUM_UPDATES * 32 * 64,
            num_envs=32,
            unroll_length=64,
            seq_len=32,
            num_minibatches=4,
            update_epochs=4,
            episode_length=200,
            eval_every=10,
            num_eval_envs=8,
        )
    )


@pytest.fixture(scope="module")
def trained(config):
    train_fn = make_train(config)
    keys = jax.random.split(jax.random.PRNGKey(0), len(ETAS))
    state, metrics = jax.jit(jax.vmap(train_fn))(keys, jnp.asarray(ETAS))
    return state, jax.tree.map(np.asarray, metrics)


def test_metrics_have_one_row_per_run_and_update(trained, config):
    _, metrics = trained
    assert set(metrics) == set(metric_names(config)) and "eval_return" in metrics
    for name, value in metrics.items():
        assert value.shape == (len(ETAS), NUM_UPDATES), name
        assert np.all(np.isfinite(value)), name
    np.testing.assert_array_equal(metrics["env_steps"][0], np.arange(1, NUM_UPDATES + 1) * 2048)


def test_each_run_uses_its_own_eta(trained):
    _, metrics = trained
    missing = metrics["missing_fraction"].mean(1)
    assert missing[0] == 0.0
    # MAR with η = 0.3: at least ζ = 1 − √0.7 ≈ 0.16 missing, at most η
    assert 0.16 <= missing[1] <= 0.3


def test_bi_ppo_learns_inverted_pendulum(trained):
    """A random policy balances ~6 steps; both runs must clearly beat that."""
    _, metrics = trained
    returns = metrics["episode_return"]
    early, late = returns[:, :3].mean(1), returns[:, -5:].mean(1)
    assert np.all(early < 15), early
    assert np.all(late > 30), late


def test_transition_model_learns(trained):
    """The model's negative log-likelihood and the belief's imputation error both fall."""
    _, metrics = trained
    nll, mse = metrics["model_nll"], metrics["imputation_mse"]
    assert np.all(nll[:, -3:].mean(1) < nll[:, :3].mean(1) - 1.0), nll
    assert mse[1, -3:].mean() < 0.5 * mse[1, :3].mean(), mse[1]


def test_final_state_is_batched_per_run_and_finite(trained, config):
    state, _ = trained
    assert state.update.shape == (len(ETAS),) and np.all(np.asarray(state.update) == NUM_UPDATES)
    np.testing.assert_allclose(state.setting.eta, ETAS)
    assert state.env.agent_state.cov.shape == (len(ETAS), config.num_envs, 4, 4)
    for leaf in jax.tree.leaves(state.params):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # the two runs were trained from different seeds
    kernel = state.params["actor_critic"]["params"]["torso"]["Dense_0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])


def test_periodic_evaluation_runs_full_episodes_and_improves(trained):
    """eval_return: evaluated at updates 1, 10, 20, 30 and carried in between."""
    _, metrics = trained
    evals = metrics["eval_return"]
    np.testing.assert_array_equal(evals[:, 1], evals[:, 0])  # carried, not re-evaluated
    assert not np.array_equal(evals[:, 9], evals[:, 8])  # re-evaluated at update 10
    assert np.all(evals[:, -1] > evals[:, 0] + 10), evals
    assert np.all(evals[:, -1] > 50), evals[:, -1]
    assert np.all(evals <= 200)  # one episode of at most 200 steps, reward <= 1 per step


def _count_conds(jaxpr) -> int:
    """How many ``cond`` equations a jaxpr holds, in the jaxprs nested in its equations too."""
    return sum(eqn.primitive.name == "cond" for eqn in equations(jaxpr))


def test_vmapped_training_evaluates_and_skips_updates_only_when_due(config):
    """Under vmap over seeds the evaluation stays a cond on an unbatched update number (a
    batched one turns it into a select that evaluates after every update), and so does the
    cond that skips the slots past ``num_active`` (a select would run every slot's update)."""
    from bippo_jax.train import make_trainer

    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    trainer = make_trainer(config)
    state = jax.eval_shape(jax.vmap(trainer.init), keys)
    scheduled = jax.make_jaxpr(jax.vmap(lambda s: trainer.run(s, 2, 0, jnp.int32(1))))(state).jaxpr
    batched = jax.make_jaxpr(jax.vmap(lambda s: trainer.run(s, 2)))(state).jaxpr
    # With a batched update number the evaluation's cond became a select, and without
    # num_active there is no slot cond: two conds fewer.
    assert _count_conds(scheduled) == _count_conds(batched) + 2


def test_typed_keys_train_as_their_raw_data_and_bad_keys_fail_naming_the_key(config):
    """``jax.random.key(seed)`` (the typed key JAX recommends) works as ``PRNGKey(seed)`` does,
    vmapped over seeds too; an int, a batch where one key is due, or another PRNG
    implementation fail at once, naming the key, not as a shape error inside the env's vmap."""
    from bippo_jax.train import make_trainer, raw_key

    np.testing.assert_array_equal(raw_key(jax.random.key(7)), jax.random.PRNGKey(7))
    trainer = make_trainer(config)
    typed = jax.eval_shape(jax.vmap(trainer.init), jax.random.split(jax.random.key(0), 2))
    plain = jax.eval_shape(jax.vmap(trainer.init), jax.random.split(jax.random.PRNGKey(0), 2))
    assert jax.tree.structure(typed) == jax.tree.structure(plain)
    assert [(x.shape, x.dtype) for x in jax.tree.leaves(typed)] == [(x.shape, x.dtype) for x in jax.tree.leaves(plain)]
    for bad, says in [
        (jnp.int32(0), "int32[]"),
        (jax.random.split(jax.random.PRNGKey(0), 2), "uint32[2, 2]"),
        (jax.random.key(0, impl="rbg"), "rbg"),
    ]:
        with pytest.raises(TypeError, match="key: ") as error:
            jax.eval_shape(trainer.init, bad)
        assert says in str(error.value)


def test_train_fn_compiles_once_for_every_spelling_of_its_arguments():
    """η and σ as Python floats, NumPy floats, float32 arrays or None (the config's), and the
    key as ``PRNGKey`` or typed ``key``, run one compiled program with the same results: to
    jit each spelling is a signature of its own, which would compile the whole run again
    (BI's: 85-96 s on a GPU). ``lower`` takes the same arguments."""
    train_fn = make_train(TINY)
    first = train_fn(jax.random.PRNGKey(0), 0.3, 1.0)
    others = [
        train_fn(jax.random.key(0), np.float64(0.3), jnp.float32(1.0)),
        train_fn(jax.random.PRNGKey(0)),
        train_fn(jax.random.PRNGKey(0), jnp.asarray(0.3), 1),
    ]
    assert train_fn.program._cache_size() == 1  # jit's count of compiled signatures
    for other in others:
        jax.tree.map(np.testing.assert_array_equal, other, first)
    assert isinstance(train_fn.lower(jax.random.key(0), 0.3), jax.stages.Lowered)  # ahead of time, as benchmarks do


def test_trainer_pieces_compile_once_for_every_spelling_of_their_arguments():
    """``Trainer.init`` as ``train_fn``; ``Trainer.run``'s ``first_update`` as a Python int, an
    int32 array or a weakly typed ``jnp.asarray(0)``: three signatures to a bare jit (measured
    before the fix: init 2 programs, run 3), each a compile of the whole update."""
    from bippo_jax.train import make_trainer

    trainer = make_trainer(TINY)
    state = trainer.init(jax.random.PRNGKey(0))
    spellings = [(jax.random.key(0), 0.3, jnp.float32(1)), (jax.random.PRNGKey(0), np.float64(0.3))]
    for other in [trainer.init(*s) for s in spellings]:
        jax.tree.map(np.testing.assert_array_equal, other, state)
    assert trainer.init.program._cache_size() == 1
    first = trainer.run(state, 1, 0)
    others = [trainer.run(state, 1, jnp.int32(0)), trainer.run(state, 1, jnp.asarray(0))]
    assert trainer.run.program._cache_size() == 1
    for other in others:
        jax.tree.map(np.testing.assert_array_equal, other, first)
    assert isinstance(trainer.run.lower(state, 1, 0), jax.stages.Lowered)
    assert isinstance(
        jax.jit(jax.vmap(trainer.init)).lower(jax.random.split(jax.random.PRNGKey(0), 2)), jax.stages.Lowered
    )


def test_jit_one_signature_gives_every_spelling_one_program_and_the_protocol_uses_it():
    """The wrapper alone, on a program cheap to compile: the same six spellings, one entry."""
    from bippo_jax.evaluate import make_protocol
    from bippo_jax.train import jit_one_signature

    config = make_config(dict(env="inverted_pendulum", eta=0.25, sigma=2.0))
    call = jit_one_signature(config, lambda key, eta, sigma: (key, eta * sigma))
    spellings = [
        (jax.random.PRNGKey(1), 0.25, 2.0),
        (jax.random.key(1), np.float64(0.25), jnp.float32(2.0)),
        (jax.random.PRNGKey(1),),
        (jax.random.PRNGKey(1), jnp.asarray(0.25), 2),
    ]
    outputs = [call(*s) for s in spellings]
    assert call.program._cache_size() == 1
    for key, product in outputs:
        np.testing.assert_array_equal(key, jax.random.PRNGKey(1))
        assert product.dtype == jnp.float32 and float(product) == 0.5
    keys, products = jax.vmap(call, in_axes=(None, 0))(jax.random.key(1), jnp.asarray([0.25, 0.5]))
    np.testing.assert_array_equal(products, [0.5, 1.0])
    # Lowered ahead of time under vmap, as the benchmarks' seeds and the sweep's probe do (a
    # ``lower`` attribute on a function would be copied onto vmap's wrapper and lower the
    # unbatched call: "got uint32[3, 2]").
    seeds = jax.random.split(jax.random.PRNGKey(1), 3)
    keys, products = (
        jax.jit(jax.vmap(call))
        .lower(seeds, jnp.ones(3), jnp.full(3, 0.5))
        .compile()(seeds, jnp.ones(3), jnp.full(3, 0.5))
    )
    np.testing.assert_array_equal(keys, seeds)
    np.testing.assert_array_equal(products, [0.5, 0.5, 0.5])
    protocol = make_protocol(make_config(dict(env="inverted_pendulum", eval_every=1, total_steps=256, num_envs=8)))
    assert protocol.run.program is not None  # built, not compiled: the protocol goes through the wrapper
