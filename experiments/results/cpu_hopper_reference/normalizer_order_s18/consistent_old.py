"""Session 18: normalize_before_update with log pi_old made consistent with the re-normalized
batch: bippo_jax.train.rollout is wrapped so that every stored log_prob is replaced by
log pi_theta_old(u | z_new), z_new = the raw observations in the statistics that absorbed
this rollout (what the update will see), u the action the behaviour policy took. PPO's ratio
then starts at exactly 1, as in the after order, while the update still sees z_new.
Not a fix (the samples came from pi(.|z_old)): a probe of whether the log pi_old mismatch is
what holds the before order at ~200.

    python consistent_old.py UPDATES SEED...
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import normalization, policy
from bippo_jax import train as train_module
from bippo_jax.config import make_config

num_updates, seeds = int(sys.argv[1]), [int(s) for s in sys.argv[2:]]
real_rollout = train_module.rollout


def consistent_rollout(env, agent, params, norm, setting, carry, key, num_chunks, seq_len):
    carry, tr, start_states, episodes = real_rollout(env, agent, params, norm, setting, carry, key, num_chunks, seq_len)
    new = normalization.update_stats(norm, tr.raw_clean, jnp.ones_like(tr.inp.mask))  # = update_normalizer (oracle)
    z_new = normalization.normalize(new, tr.raw_clean)
    inp = tr.inp._replace(obs=z_new, clean_obs=z_new)
    out = jax.vmap(jax.vmap(jax.vmap(lambda i: agent.step(params, (), i, jnp.ones(z_new.shape[-1:]))[1])))(inp)
    log_prob = policy.distribution(out.loc, out.log_std).log_prob(tr.action)
    return carry, tr._replace(log_prob=log_prob), start_states, episodes


train_module.rollout = consistent_rollout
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
        normalize_before_update=True,
    )
)
trainer = train_module.make_trainer(config)
run5 = jax.jit(lambda s, first: trainer.run(s, 5, first))
for seed in seeds:
    state = trainer.init(jax.random.PRNGKey(seed))
    evals = []
    for chunk in range(num_updates // 5):
        state, m = run5(state, jnp.int32(5 * chunk))
        evals.append(float(np.asarray(m["eval_return"])[-1]))
        print(
            f"  seed {seed} update {5 * chunk + 5} eval {evals[-1]:.1f} max approx_kl {np.max(m['approx_kl']):.3f}",
            flush=True,
        )
    print(
        f"seed {seed} consistent log pi_old, eval every 5 updates: {np.round(evals).astype(int).tolist()}", flush=True
    )
