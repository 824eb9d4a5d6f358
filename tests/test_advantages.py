"""``recompute_advantages``: GAE redone before every epoch with the current parameters.

With one epoch the parameters that recompute V are the rollout's, so the run must equal
the default one (this checks that the whole batch is re-run, re-filtered for BI, and put
back in the right order); with two epochs the second epoch's targets must change.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bippo_jax.config import make_config
from bippo_jax.train import make_train

LOSSES = ("policy_objective", "value_loss", "model_nll", "approx_kl", "grad_norm")


def run(recompute: bool, epochs: int):
    config = make_config(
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
            update_epochs=epochs,
            recompute_advantages=recompute,
        )
    )
    state, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(3))
    return state, jax.tree.map(np.asarray, metrics)


@pytest.mark.parametrize("epochs", [1, 2])
def test_recomputed_advantages(epochs):
    base_state, base = run(False, epochs)
    state, fresh = run(True, epochs)
    if epochs == 1:
        for name in LOSSES:
            np.testing.assert_allclose(fresh[name], base[name], rtol=2e-4, atol=1e-6, err_msg=name)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6), state.params, base_state.params
        )
    else:
        # The first update's first epoch is shared; its second sees new targets.
        assert not np.allclose(fresh["value_loss"][0], base["value_loss"][0], rtol=1e-3)
        assert np.all(np.isfinite(fresh["value_loss"]))
