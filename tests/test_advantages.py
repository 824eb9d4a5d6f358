"""Update options that re-run the batch: ``recompute_advantages`` and ``refilter``.

``recompute_advantages``: GAE redone before every epoch with the current parameters. With
one epoch the parameters that recompute V are the rollout's, so the run must equal the
default one (this checks that the whole batch is re-run, re-filtered for BI, and put back in
the right order); with two epochs the second epoch's targets must change.

``refilter=epoch``: the whole batch re-filtered once per epoch. With one minibatch per epoch
the epoch's starting parameters are the gradient step's, so both modes must train
identically (this checks that the batch-wide re-filtering starts every sequence from its
stored belief and lines each step up with its own inputs after the shuffle); with several
minibatches the later ones see beliefs from earlier parameters, so the runs must differ, a
little.

``refilter=rollout``: no re-filtering, the states the rollout carried; with one gradient
step per update they are that step's own, so it must train as re-filtering does.

``recompute_advantages=minibatch`` (GAE inside every minibatch, as Brax's PPO) and
``normalize_before_update`` (Brax's order of normalizer and update) are checked further down.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from bippo_jax.config import ConfigError, make_config
from bippo_jax.train import make_train

LOSSES = ("policy_objective", "value_loss", "model_nll", "approx_kl", "grad_norm")


def run(**overrides):
    """(final state, metrics) of a 3-update BI run; runs of equal configs are shared (each
    costs a compile), however their overrides are spelled."""
    return _run(
        make_config(
            dict(
                env="inverted_pendulum",
                backend="spring",
                method="bi",
                mechanism="mar",
                eta=0.3,
                total_steps=3 * 16 * 32,
                num_envs=16,
                unroll_length=32,
                seq_len=8,
                num_minibatches=4,
            )
            | overrides
        )
    )


@functools.cache
def _run(config):
    state, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(3))
    return state, jax.tree.map(np.asarray, metrics)


def assert_same_training(run_a, run_b):
    """Two runs' losses per update and final parameters agree (float32 reordering only)."""
    (state_a, metrics_a), (state_b, metrics_b) = run_a, run_b
    for name in LOSSES:
        np.testing.assert_allclose(metrics_a[name], metrics_b[name], rtol=2e-4, atol=1e-6, err_msg=name)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6), state_a.params, state_b.params)


# One update's layout whose only gradient step sees the rollout's parameters: shared by
# the runs that must then train exactly as GAE on the rollout does.
ONE_STEP = dict(update_epochs=1, num_minibatches=1, advantage_horizon=4)


@pytest.mark.parametrize("epochs", [1, 2])
def test_recomputed_advantages(epochs):
    layout = ONE_STEP if epochs == 1 else dict(update_epochs=epochs)
    base_state, base = run(**layout)
    state, fresh = run(**layout, recompute_advantages="epoch")
    if epochs == 1:
        assert_same_training((state, fresh), (base_state, base))
    else:
        # The first update's first epoch is shared; its second sees new targets.
        assert not np.allclose(fresh["value_loss"][0], base["value_loss"][0], rtol=1e-3)
        assert np.all(np.isfinite(fresh["value_loss"]))


@pytest.mark.parametrize("minibatches", [1, 4])
def test_refilter_per_epoch(minibatches):
    base_state, base = run(update_epochs=2, num_minibatches=minibatches)
    state, per_epoch = run(update_epochs=2, num_minibatches=minibatches, refilter="epoch")
    for name in LOSSES:
        assert np.all(np.isfinite(per_epoch[name])), name
    if minibatches == 1:
        assert_same_training((state, per_epoch), (base_state, base))
    else:
        assert not np.allclose(per_epoch["model_nll"], base["model_nll"], rtol=1e-6, atol=0)
        np.testing.assert_allclose(per_epoch["model_nll"][0], base["model_nll"][0], rtol=0.05)


def test_refilter_from_the_rollout():
    """``refilter=rollout`` reads the states the rollout carried (ψ' = the rollout's
    parameters): with one gradient step per update those are the step's own beliefs, so it
    trains as re-filtering does; with later steps it departs, a little."""
    assert_same_training(run(**ONE_STEP, refilter="rollout"), run(**ONE_STEP))
    state, rollout = run(update_epochs=2, refilter="rollout")
    for name in LOSSES:
        assert np.all(np.isfinite(rollout[name])), name
    _, per_epoch = run(update_epochs=2, refilter="epoch")
    assert not np.allclose(rollout["model_nll"], per_epoch["model_nll"], rtol=1e-6, atol=0)
    np.testing.assert_allclose(rollout["model_nll"][0], per_epoch["model_nll"][0], rtol=0.05)


def test_refilter_rejects_unknown_values_and_rollout_states_in_other_units():
    with pytest.raises(ConfigError, match="refilter='update' is unknown; allowed: minibatch, epoch, rollout"):
        make_config({"refilter": "update"})
    with pytest.raises(ConfigError, match="refilter='rollout' reads the states the rollout carried"):
        make_config({"refilter": "rollout", "normalize_before_update": True})


# ---- recompute_advantages=minibatch: GAE inside each minibatch, as Brax's PPO ----------


def test_sequence_advantages_equal_gae_over_the_rollout():
    """Per-sequence GAE, each sequence bootstrapped from V of the step after it, is the
    rollout's windowed GAE when the window divides the sequence (both estimators)."""
    from types import SimpleNamespace

    from bippo_jax import losses
    from bippo_jax.train import sequence_advantages

    rng = np.random.default_rng(0)
    T, B, L, window = 12, 3, 6, 3
    rewards, values = rng.normal(size=(T, B)), rng.normal(size=(T, B))
    bootstrap = rng.normal(size=(B,))
    terminations = (rng.random((T, B)) < 0.15).astype(np.float32)
    truncations = ((rng.random((T, B)) < 0.15) & (terminations == 0)).astype(np.float32)
    assert terminations.any() and truncations.any()

    def to_sequences(x):  # [T, B] -> [T/L · B, L], the trainer's order (chunk-major)
        return x.reshape(T // L, L, B).transpose(0, 2, 1).reshape(-1, L)

    following = np.concatenate([values[L::L], bootstrap[None]])  # V after each chunk [C, B]
    values_ext = np.concatenate([to_sequences(values), following.reshape(-1, 1)], axis=1)
    batch = SimpleNamespace(
        rewards=to_sequences(rewards),
        transitions=SimpleNamespace(termination=to_sequences(terminations), truncation=to_sequences(truncations)),
    )
    for estimator in ("gae", "brax"):
        config = make_config(
            dict(advantage_horizon=window, gamma=0.9, gae_lambda=0.8, advantage_estimator=estimator, unroll_length=12)
            | dict(seq_len=L, recompute_advantages="minibatch", num_envs=4, num_minibatches=2)
        )
        advantages, targets = sequence_advantages(config, batch, values_ext)
        ref_adv, ref_tgt = losses.gae(
            rewards, values, bootstrap, terminations, truncations, 0.9, 0.8, window=window, estimator=estimator
        )
        np.testing.assert_allclose(advantages, to_sequences(np.asarray(ref_adv)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(targets, to_sequences(np.asarray(ref_tgt)), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("refilter", ["minibatch", "epoch", "rollout"])
def test_advantages_per_minibatch(refilter):
    """With one gradient step per update the minibatch's V is the rollout's, so recomputing
    GAE inside it must train exactly as GAE on the rollout: this checks each sequence's
    bootstrap step (the next sequence's first input, or the pending one after the last
    chunk), for BI re-filtered one step past the sequence, and that it has no loss."""
    # the baseline is shared: with one minibatch both refilter modes train alike (above)
    assert_same_training(run(**ONE_STEP, refilter=refilter, recompute_advantages="minibatch"), run(**ONE_STEP))


def test_recompute_advantages_values():
    assert make_config({"recompute_advantages": "true"}).recompute_advantages == "epoch"
    assert make_config({"recompute_advantages": "False"}).recompute_advantages == "never"
    assert make_config({"recompute_advantages": True}).recompute_advantages == "epoch"  # saved configs
    with pytest.raises(ConfigError, match="recompute_advantages='always' is unknown; allowed: never, epoch, minibatch"):
        make_config({"recompute_advantages": "always"})
    with pytest.raises(
        ConfigError, match=r"its window \(advantage_horizon=0, i.e. 64 steps\) does not divide seq_len=32"
    ):
        make_config({"recompute_advantages": "minibatch"})
    with pytest.raises(ConfigError, match="advantage_horizon=16, i.e. 16 steps"):
        make_config({"recompute_advantages": "minibatch", "advantage_horizon": 16, "seq_len": 8})
    make_config({"recompute_advantages": "minibatch", "advantage_horizon": 4, "seq_len": 8})


# ---- normalize_before_update: Brax's order -------------------------------------------


def test_normalize_before_update():
    """With learning (almost) off, both orders roll out alike: the normalizer absorbs the same
    batches, and the beliefs carried out of each rollout are mapped into the new units once,
    before the update or after it. The update itself sees the batch in other units, so
    its losses differ."""
    layout = dict(learning_rate=1e-12, update_epochs=1)
    (before, before_metrics), (after, after_metrics) = run(**layout, normalize_before_update=True), run(**layout)
    for a, b in ((before.norm, after.norm), (before.env.agent_state, after.env.agent_state)):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5), a, b)
    assert not np.allclose(before_metrics["value_loss"], after_metrics["value_loss"], rtol=1e-3)
    for name in LOSSES:
        assert np.all(np.isfinite(before_metrics[name])), name
