"""Session 17: 15 updates of the oracle on the CPU Hopper layout, with the normalizer updated
before the update (argument 1) or after it (0); prints the update metrics per update.

    python experiments/results/cpu_hopper_reference/brax_options_s17/normalizer_order_diag.py 1
"""

import sys

import jax
import numpy as np

from bippo_jax.config import make_config
from bippo_jax.train import make_trainer

before = sys.argv[1] == "1"
config = make_config(
    dict(
        preset="gpu",
        env="hopper",
        episode_length=1000,
        total_steps=15 * 64 * 80,
        num_envs=64,
        unroll_length=80,
        num_minibatches=8,
        advantage_horizon=10,
        seq_len=10,
        sigma=1.0,
        eta=0.0,
        method="ppo",
        eval_every=0,
        policy="tanh_gaussian",
        entropy_coef=0.01,
        clip_eps=0.3,
        adam_eps=1e-8,
        advantage_estimator="brax",
        actor_critic_init="lecun_uniform",
        recompute_advantages="epoch",
        normalize_before_update=before,
    )
)
trainer = make_trainer(config)
state, metrics = trainer.run(trainer.init(jax.random.PRNGKey(0)), config.num_updates)
metrics = jax.tree.map(np.asarray, metrics)
print("before" if before else "after")
for name in ("approx_kl", "clip_fraction", "entropy", "value_loss", "episode_return"):
    print(f"{name:15s}", " ".join(f"{v:8.3f}" for v in metrics[name]))
print("norm std", np.asarray(np.sqrt(state.norm.m2 / state.norm.count)).round(2))
