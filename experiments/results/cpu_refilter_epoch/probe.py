"""Session 6 probe: BI trained with refilter=minibatch and =epoch, the training metrics every third update.

python experiments/results/cpu_refilter_epoch/probe.py SIGMA
"""

import sys

import jax
import numpy as np

from bippo_jax.config import make_config
from bippo_jax.train import make_train

SETTINGS = dict(
    env="inverted_pendulum",
    backend="spring",
    method="bi",
    mechanism="mar",
    eta=0.3,
    preset="paper",
    num_envs=128,
    unroll_length=64,
    seq_len=16,
    num_minibatches=8,
    update_epochs=4,
    total_steps=128 * 64 * 24,
    eval_every=0,
)

results = {}
for mode in ("minibatch", "epoch"):
    config = make_config(dict(SETTINGS, sigma=float(sys.argv[1]), refilter=mode))
    _, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    results[mode] = jax.tree.map(np.asarray, metrics)
for name in ("model_nll", "imputation_mse", "episode_return"):
    for mode, metrics in results.items():
        print(name, mode, np.array2string(metrics[name][::3], precision=4, max_line_width=200))
