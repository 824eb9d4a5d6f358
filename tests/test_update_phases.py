"""The update's phases (``bippo_jax.update``), each on its own, and composed as the trainer's step.

One tiny BI-PPO config on the cheap ``spring`` inverted pendulum; the phases are jitted one
by one, as a tool that swaps one of them (Brax's update on the trainer's own batch) runs them.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bippo_jax import losses, normalization, update
from bippo_jax.config import make_config
from bippo_jax.objective import to_sequences
from bippo_jax.train import make_trainer

CONFIG = make_config(
    dict(
        env="inverted_pendulum",
        backend="spring",
        method="bi",
        eta=0.3,
        sigma=1.0,
        num_envs=4,
        unroll_length=8,
        seq_len=4,
        num_minibatches=2,
        update_epochs=2,
        total_steps=2 * 4 * 8,
        eval_every=0,
    )
)


@functools.cache
def phases():
    """The trainer, its first state, and one update run phase by phase (each phase jitted)."""
    trainer = make_trainer(CONFIG)
    setup = trainer.setup
    state = trainer.init(jax.random.PRNGKey(3))
    keys = update.update_keys(state.key)
    collected = jax.jit(functools.partial(update.collect, setup))(state, keys.rollout, keys.bootstrap)
    prepared = jax.jit(functools.partial(update.make_batch, setup))(state, collected, keys.bootstrap)
    learn = jax.jit(functools.partial(update.learner(setup), setup))
    learned = learn(prepared, state.params, state.opt_state, keys.epochs)
    finish = jax.jit(functools.partial(update.finish, setup), static_argnums=4)
    after, metrics = finish(state, collected, prepared, learned, None, keys.eval, keys.next)
    return trainer, state, collected, prepared, learned, after, metrics


def test_sequences_round_trip_and_what_follows_each():
    setup = phases()[0].setup
    c, length, b = setup.num_chunks, CONFIG.seq_len, CONFIG.num_envs
    x = jnp.arange(CONFIG.unroll_length * b, dtype=jnp.float32).reshape(CONFIG.unroll_length, b)  # [T, B]
    sequences = to_sequences(update.chunked(setup, x))  # [C·B, L]: chunk-major, env-minor
    assert sequences.shape == (c * b, length)
    np.testing.assert_array_equal(sequences[1], x[:length, 1])  # chunk 0, env 1
    np.testing.assert_array_equal(sequences[b + 2], x[length : 2 * length, 2])  # chunk 1, env 2
    np.testing.assert_array_equal(update.from_sequences(setup, sequences), x)
    pending = -jnp.arange(b, dtype=jnp.float32) - 1.0
    after = update.following(setup, update.chunked(setup, x), pending)
    np.testing.assert_array_equal(after[:b], x[length])  # chunk 0's sequences: chunk 1's first step
    np.testing.assert_array_equal(after[(c - 1) * b :], pending)  # the last chunk's: the pending step


def test_make_batch_holds_gae_of_the_rollout_in_sequences():
    _, state, collected, prepared, *_ = phases()
    t = collected.transitions
    flat = lambda x: x.reshape((CONFIG.unroll_length,) + x.shape[2:])  # noqa: E731
    # the rewards the update learns from: the rollout's, normalized by the discounted return's std
    np.testing.assert_allclose(
        prepared.rewards[0],
        jnp.clip(flat(t.env_reward)[0] / normalization.std(prepared.reward_stats)[0], -10, 10),
        rtol=1e-6,
    )
    advantages, targets = losses.gae(
        prepared.rewards,
        flat(t.value),
        collected.pending.value,
        flat(t.termination),
        flat(t.truncation),
        CONFIG.gamma,
        CONFIG.gae_lambda,
    )
    np.testing.assert_allclose(
        prepared.batch.advantages, to_sequences(update.chunked(phases()[0].setup, advantages)), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        prepared.batch.targets, to_sequences(update.chunked(phases()[0].setup, targets)), rtol=1e-5, atol=1e-6
    )
    # normalize_before_update=false: the update sees the rollout's statistics
    jax.tree.map(np.testing.assert_array_equal, prepared.norm, state.norm)


def test_finish_counts_only_observed_entries_into_the_normalizer():
    _, state, collected, _, _, after, _ = phases()
    observed = np.asarray(collected.transitions.inp.mask).sum(axis=(0, 1, 2))  # per observation entry
    np.testing.assert_allclose(np.asarray(after.norm.count) - np.asarray(state.norm.count), observed)


def test_learner_is_chosen_when_the_trainer_is_built():
    setup = phases()[0].setup
    assert update.learner(setup) is update.joint_update
    assert update.learner(setup._replace(config=dataclasses.replace(CONFIG, model_epochs=1))) is update.two_phase_update


def test_phases_run_apart_equal_the_trainers_update():
    trainer, state, *_, after, metrics = phases()
    expected, expected_metrics = trainer.run(state, 1)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), after, expected)
    for name, value in metrics.items():
        np.testing.assert_allclose(value, expected_metrics[name][0], rtol=1e-5, atol=1e-6, err_msg=name)


def _quadratic_step(max_grad_norm: float):
    """``update.sgd_step_on`` for J(w) = [w · x, |w|²] (two terms) on a minibatch x, with Adam."""
    setup = type("Setup", (), {})()
    setup.config = dataclasses.replace(CONFIG, max_grad_norm=max_grad_norm)
    setup.optimizer = setup.model_optimizer = optax.adam(0.1)

    def loss(params, x, noise_var, key):
        return jnp.stack([jnp.sum(params["w"] * x), jnp.sum(params["w"] ** 2)]), {}

    return jax.jit(update.sgd_step_on(setup, None, loss)), setup.optimizer


def test_a_nonfinite_gradient_leaves_the_parameters_and_adam_as_they_were():
    """One NaN/Inf entry of a minibatch's gradient: the step is skipped (params and Adam's
    moments unchanged, ``skipped_steps`` 1), and the next finite step is the one a run
    without the bad minibatch takes, for clipped and unclipped gradients alike."""
    for max_grad_norm in (0.5, float("inf")):
        step, adam = _quadratic_step(max_grad_norm)
        params = {"w": jnp.array([1.0, -2.0, 0.5])}
        carry = (params, adam.init(params), jnp.zeros(()))
        good = jnp.array([0.3, 0.1, -0.2])
        for bad_entry in (jnp.nan, jnp.inf):
            bad = good.at[1].set(bad_entry)
            after_bad, metrics = step(carry, (bad, jax.random.PRNGKey(0)))
            assert float(metrics["skipped_steps"]) == 1.0
            jax.tree.map(np.testing.assert_array_equal, after_bad[:2], carry[:2])
            after_good, metrics = step(after_bad, (good, jax.random.PRNGKey(0)))
            assert float(metrics["skipped_steps"]) == 0.0
            direct, _ = step(carry, (good, jax.random.PRNGKey(0)))
            jax.tree.map(np.testing.assert_array_equal, after_good[:2], direct[:2])
            assert not np.allclose(after_good[0]["w"], params["w"])  # a finite step does move


def test_histories_saved_before_a_metric_existed_extend_with_zeros():
    """A run or grid saved before ``skipped_steps`` existed resumes: the metric reads 0 over
    the saved updates (such a run's parameters stayed finite, so it skipped no step)."""
    from bippo_jax.run_io import extend_history

    saved = {"grad_norm": np.ones((3, 4))}
    new = {"grad_norm": np.full((3, 2), 2.0), "skipped_steps": np.full((3, 2), 0.5)}
    merged = extend_history(saved, new)
    np.testing.assert_array_equal(merged["grad_norm"], np.concatenate([saved["grad_norm"], new["grad_norm"]], 1))
    np.testing.assert_array_equal(merged["skipped_steps"], [[0, 0, 0, 0, 0.5, 0.5]] * 3)
    assert extend_history({}, new) == new


def test_the_trainer_warns_when_a_chunk_skipped_a_gradient_step(capsys):
    """The command-line trainer names the first update that skipped a step, once a chunk."""
    from bippo_jax import runner

    class Progress:
        def flush(self):
            pass

    runner._warn_nonfinite("skipped_steps", np.zeros((2, 5)), 11, Progress())
    assert capsys.readouterr().err == ""
    skipped = np.zeros((2, 5))
    skipped[1, 2], skipped[0, 4] = 1 / 320, 2 / 320
    runner._warn_nonfinite("skipped_steps", skipped, 11, Progress())
    err = capsys.readouterr().err
    assert "in 2 update(s) from update 13" in err and "0.00625" in err
    runner._warn_nonfinite("belief_fallbacks", np.zeros((2, 5)), 11, Progress())
    assert capsys.readouterr().err == ""
    runner._warn_nonfinite("belief_fallbacks", skipped, 11, Progress())
    err = capsys.readouterr().err
    assert "non-finite belief was replaced in 2 update(s) from update 13" in err
