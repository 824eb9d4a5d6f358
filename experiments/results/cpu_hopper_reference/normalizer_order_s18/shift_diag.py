"""Session 18: what the normalizer's move does to log pi_old, update by update.

Runs the s17 diagnostic's config (CPU Hopper layout, oracle ppo, adv_lecun_normbefore set)
one update at a time. Before each update it re-collects that update's rollout (same keys as
update_step) and measures, with the parameters the update starts from, the pure effect of
re-normalizing the batch with the statistics that absorbed it:
  log r = log pi(u | z_new) - log pi_old(u | z_old)  (the ratio at the update's first step).

    python shift_diag.py BEFORE(0/1) UPDATES [STD_MIN]
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import normalization, policy
from bippo_jax.config import make_config
from bippo_jax.rollout import rollout
from bippo_jax.train import make_trainer

before = sys.argv[1] == "1"
num_updates = int(sys.argv[2])
if len(sys.argv) > 3:
    normalization.STD_MIN = float(sys.argv[3])
config = make_config(
    dict(
        preset="gpu",
        env="hopper",
        episode_length=1000,
        total_steps=num_updates * 64 * 80,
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
agent, env = trainer.agent, trainer.env
run1 = jax.jit(lambda s: trainer.run(s, 1))


@jax.jit
def shift(state, params):
    _, k_rollout, _, _, _ = jax.random.split(state.key, 5)
    _, tr, _, _ = rollout(env, agent, state.params, state.norm, state.setting, state.env, k_rollout, 8, 10)
    new = normalization.update_stats(state.norm, tr.raw_clean, jnp.ones_like(tr.inp.mask))
    z_old = tr.inp.clean_obs
    z_new = normalization.normalize(new, tr.raw_clean)
    inp = tr.inp._replace(clean_obs=z_new, obs=z_new)
    step = lambda i: agent.step(params, (), i, jnp.ones((11,)))[1]  # noqa: E731
    out = jax.vmap(jax.vmap(jax.vmap(step)))(inp)
    out_old = jax.vmap(jax.vmap(jax.vmap(step)))(tr.inp)
    lp_new = policy.distribution(out.loc, out.log_std).log_prob(tr.action)
    lr = (lp_new - tr.log_prob).reshape(-1)
    lr_oldz = (policy.distribution(out_old.loc, out_old.log_std).log_prob(tr.action) - tr.log_prob).reshape(-1)
    recompute_err = jnp.abs(policy.distribution(out_old.loc, out_old.log_std).log_prob(tr.action) - tr.log_prob).max()
    sigma = jnp.exp(out_old.log_std).reshape(-1, 3)
    dloc = (jnp.abs(out.loc - out_old.loc) / jnp.exp(out_old.log_std)).reshape(-1, 3)
    dz = (z_new - z_old).reshape(-1, 11)
    return dict(
        lr=lr,
        lr_oldz=lr_oldz,
        zmax=jnp.abs(z_old).max(-1).reshape(-1),
        recompute_err=recompute_err,
        sigma=sigma,
        dloc=dloc,
        dz=dz,
        old_mean=state.norm.mean,
        new_mean=new.mean,
        old_std=normalization.std(state.norm),
        new_std=normalization.std(new),
        z_old=z_old.reshape(-1, 11),
        u=tr.action.reshape(-1, 3),
    )


state = trainer.init(jax.random.PRNGKey(0))
np.set_printoptions(precision=3, suppress=True, linewidth=200)
print("before" if before else "after", "STD_MIN", normalization.STD_MIN)
print(
    "upd  kl_shift  frac|r-1|>.3  q99|logr|  max|logr|  recomp_err  | ret   pkl    clipf"
    " | kl_end(update's z) top1%share  kl_end(other z) | min norm std, sigma q01/q50 per action dim"
)


def kl(lr):
    r = np.exp(lr)
    return np.mean(r - 1 - lr), np.sort(r - 1 - lr)[-len(lr) // 100 :].sum() / max((r - 1 - lr).sum(), 1e-12)


for u in range(num_updates):
    d = jax.tree.map(np.asarray, shift(state, state.params))
    lr = d["lr"]
    r = np.exp(lr)
    kl0 = np.mean(r - 1 - lr)
    new_state, m = run1(state)
    m = jax.tree.map(lambda x: float(np.asarray(x)[0]), m)
    e = jax.tree.map(np.asarray, shift(state, new_state.params))
    ke, share = kl(e["lr"] if before else e["lr_oldz"])
    ko, _ = kl(e["lr_oldz"] if before else e["lr"])
    state = new_state
    print(
        f"{u + 1:3d}  {kl0:8.4f}  {np.mean(np.abs(r - 1) > 0.3):10.4f}  {np.quantile(np.abs(lr), 0.99):8.3f}"
        f"  {np.abs(lr).max():8.2f}  {d['recompute_err']:.1e}   | {m['episode_return']:6.1f} {m['approx_kl']:.3f}"
        f" {m['clip_fraction']:.3f} | {ke:8.3f} {share:6.2f} {ko:8.3f} | {d['new_std'].min():.3f}"
        f" {np.quantile(d['sigma'], 0.01, axis=0)} {np.median(d['sigma'], 0)}",
        flush=True,
    )
    if u > 0:
        print("      mean shift/new_std", (d["new_mean"] - d["old_mean"]) / d["new_std"])
        print("      std ratio new/old  ", d["new_std"] / d["old_std"])
    if ke > 0.5:
        lre = e["lr"] if before else e["lr_oldz"]
        for i in np.argsort(-np.abs(lre))[:5]:
            print(
                f"      END sample {i}: logr {lre[i]:9.2f} (start {lr[i] if before else d['lr_oldz'][i]:7.2f})"
                f"  sigma_old {d['sigma'][i]}  max|z_old| {d['zmax'][i]:.1f}"
            )
        print(
            "      END: share of samples with |logr|>1",
            np.mean(np.abs(lre) > 1),
            " max|z_old| q50/q99",
            np.quantile(d["zmax"], [0.5, 0.99]),
        )
    if kl0 > 0.2:
        top = np.argsort(-np.abs(lr))[:5]
        for i in top:
            print(
                f"      sample {i}: logr {lr[i]:8.2f}  sigma {d['sigma'][i]}"
                f"  |dloc|/sigma {d['dloc'][i]}  u {d['u'][i]}"
            )
            print(f"        z_old {d['z_old'][i]}\n        dz    {d['dz'][i]}")
        print("      median sigma per action dim", np.median(d["sigma"], 0), " min", d["sigma"].min(0))
        print(
            "      share of KL from top 1% samples", np.sort(r - 1 - lr)[-len(lr) // 100 :].sum() / (r - 1 - lr).sum()
        )
