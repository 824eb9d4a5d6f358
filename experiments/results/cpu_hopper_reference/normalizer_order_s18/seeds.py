"""Session 18: the README's oracle config (adv_lecun set) with both normalizer orders, seed
after seed (one process, each order's trainer compiled once): ``seeds.py UPDATES SEED...``
(UPDATES a multiple of 5). For every seed s (PRNGKey(s)) the before-order run, then the
after-order run. Evaluation as brax_reference (every 5 updates, 64 envs, sampled actions).
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax.config import make_config
from bippo_jax.train import make_trainer

num_updates, seeds = int(sys.argv[1]), [int(s) for s in sys.argv[2:]]


def programs(before):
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
    return trainer.init, jax.jit(lambda s, first: trainer.run(s, 5, first))


orders = {True: programs(True), False: programs(False)}
for seed in seeds:
    for before in (True, False):
        init, run5 = orders[before]
        state = init(jax.random.PRNGKey(seed))
        evals = []
        for chunk in range(num_updates // 5):
            state, m = run5(state, jnp.int32(5 * chunk))
            evals.append(float(np.asarray(m["eval_return"])[-1]))
            print(f"  seed {seed} before={before} update {5 * chunk + 5} eval {evals[-1]:.1f}", flush=True)
        print(f"seed {seed} before={before:d} eval every 5 updates: {np.round(evals).astype(int).tolist()}", flush=True)
