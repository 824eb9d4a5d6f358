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


@pytest.mark.parametrize("epochs", [1, 2])
def test_recomputed_advantages(epochs):
    base_state, base = run(update_epochs=epochs)
    state, fresh = run(update_epochs=epochs, recompute_advantages=True)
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


def test_refilter_rejects_unknown_values():
    with pytest.raises(ConfigError, match="refilter='update' is unknown; allowed: minibatch, epoch"):
        make_config({"refilter": "update"})
