import sys, jax, numpy as np
from bippo_jax.config import make_config
from bippo_jax.train import make_trainer
before = sys.argv[1] == "1"
c = make_config(dict(preset="gpu", env="hopper", episode_length=1000, total_steps=15*64*80, num_envs=64, unroll_length=80,
    num_minibatches=8, advantage_horizon=10, seq_len=10, sigma=1.0, eta=0.0, method="ppo", eval_every=0,
    policy="tanh_gaussian", entropy_coef=0.01, clip_eps=0.3, adam_eps=1e-8, advantage_estimator="brax",
    actor_critic_init="lecun_uniform", recompute_advantages="epoch", normalize_before_update=before))
t = make_trainer(c)
s = t.init(jax.random.PRNGKey(0))
s, m = t.run(s, c.num_updates)
m = jax.tree.map(np.asarray, m)
print("before" if before else "after")
for k in ("approx_kl", "clip_fraction", "entropy", "value_loss", "episode_return"):
    print(f"{k:15s}", " ".join(f"{v:8.3f}" for v in m[k]))
print("norm std", np.asarray(jax.numpy.sqrt(s.norm.m2/s.norm.count)).round(2))
