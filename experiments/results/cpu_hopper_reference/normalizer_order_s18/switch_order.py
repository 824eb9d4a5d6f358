"""Session 18: the README's 300k-step oracle run (adv_lecun set, seed 0), with the normalizer
order switched after update K: ``switch_order.py FIRST K`` runs updates 1..K with
normalize_before_update=FIRST (0/1) and K+1..58 with the other order. The two trainers share
one TrainState (same structure); evaluation as brax_reference (every 5 updates, 64 envs,
sampled actions).
"""

import sys

import jax
import numpy as np

from bippo_jax.config import make_config
from bippo_jax.train import make_trainer

first, switch_at = sys.argv[1] == "1", int(sys.argv[2])


def trainer_for(before):
    config = make_config(
        dict(
            preset="gpu",
            env="hopper",
            episode_length=1000,
            total_steps=300_000,
            num_envs=64,
            unroll_length=80,
            num_minibatches=8,
            advantage_horizon=10,
            seq_len=10,
            sigma=1.0,
            eta=0.0,
            method="ppo",
            eval_every=5,
            num_eval_envs=64,
            deterministic_eval=False,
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
    return config, trainer, jax.jit(lambda s: trainer.run(s, 1))


config, trainer, run_first = trainer_for(first)
_, _, run_second = trainer_for(not first)
state = trainer.init(jax.random.PRNGKey(0))
print(f"updates 1..{switch_at}: before={first}; {switch_at + 1}..{config.num_updates}: before={not first}")
for u in range(1, config.num_updates + 1):
    state, m = (run_first if u <= switch_at else run_second)(state)
    m = jax.tree.map(lambda x: float(np.asarray(x)[0]), m)
    if u % 5 == 0 or u == config.num_updates or u == switch_at:
        print(
            f"update {u:3d} steps {int(m['env_steps']):7d} train_return {m['episode_return']:7.1f}"
            f" eval {m['eval_return']:7.1f} approx_kl {m['approx_kl']:.3f} entropy {m['entropy']:.3f}",
            flush=True,
        )
