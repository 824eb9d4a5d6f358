"""Each baseline trains through the same trainer and improves: a tiny run per method.

Inverted pendulum on Brax's ``spring`` backend (its env step compiles ~3x faster than MJX's
on the CPU; a random policy balances ~20 steps there), 30% MCAR missingness, σ = 1,
25 updates of 32 envs × 64 steps. One compile per method.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bippo_jax.config import make_config
from bippo_jax.train import make_train

NUM_UPDATES = 25


def train(method: str, **overrides):
    config = make_config(
        dict(
            env="inverted_pendulum",
            backend="spring",
            method=method,
            mechanism="mcar",
            eta=0.3,
            total_steps=NUM_UPDATES * 32 * 64,
            num_envs=32,
            unroll_length=64,
            seq_len=16,
            num_minibatches=4,
            update_epochs=4,
            episode_length=200,
            **overrides,
        )
    )
    _, metrics = make_train(config)(jax.random.PRNGKey(0))
    return jax.tree.map(np.asarray, metrics)


@pytest.mark.parametrize(
    "method, overrides",
    [("fa", {}), ("bmi", {"num_imputations": 3}), ("ei", {}), ("dr", {"lstm_size": 32}), ("adr", {"lstm_size": 32})],
)
def test_baseline_trains_and_improves(method, overrides):
    metrics = train(method, **overrides)
    for name, value in metrics.items():
        assert value.shape == (NUM_UPDATES,) and np.all(np.isfinite(value)), name
    returns = metrics["episode_return"]
    early, late = returns[:3].mean(), returns[-5:].mean()
    assert early < 40, returns
    assert late > 100 and late > early + 50, returns
    missing = metrics["missing_fraction"].mean()
    assert 0.27 < missing < 0.33, missing
    if method in ("bmi", "ei"):  # methods with a model of their own report its loss
        assert np.all(metrics["model_nll"] != 0.0)
    else:
        assert np.all(metrics["model_nll"] == 0.0)
