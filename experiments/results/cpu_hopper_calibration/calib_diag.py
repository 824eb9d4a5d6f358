"""Per-component calibration of BI-PPO's belief: prior vs posterior, deterministic vs sampled actions,
and the transition model's one-step error from the true previous state."""
import sys, numpy as np, jax, jax.numpy as jnp
from bippo_jax.inference import load_run
from bippo_jax import normalization
from bippo_jax.envs import make_env
from bippo_jax.rollout import reset, env_step, noise_variance
from bippo_jax.belief import Belief, predict_prior

run_dir, which = sys.argv[1], sys.argv[2]
num_envs = int(sys.argv[3]) if len(sys.argv) > 3 else 16
run = load_run(run_dir, which)
cfg = run.config
env = make_env(cfg.env, cfg.resolved_backend, cfg.episode_length, cfg.action_repeat)
agent, params, norm, setting = run.agent, run.params, run.norm, run.setting
imp = agent.imputer
D = agent.obs_dim
T = cfg.episode_length

def episode(key, deterministic):
    k_reset, k_steps = jax.random.split(key)
    carry = reset(env, agent, params, k_reset, num_envs, setting)
    def step(state, k):
        carry, alive = state
        prev_belief = carry.agent_state
        carry, (tr, _) = env_step(env, agent, params, norm, setting, carry, k, deterministic=deterministic)
        rec = dict(clean=normalization.normalize(norm, tr.raw_clean), obs=tr.inp.obs, mask=tr.inp.mask,
                   prev_action=tr.inp.prev_action, is_first=tr.inp.is_first,
                   post_mean=carry.agent_state.mean, post_cov=carry.agent_state.cov,
                   prev_mean=prev_belief.mean, prev_cov=prev_belief.cov, alive=alive)
        alive = alive & ~(tr.termination + tr.truncation > 0)
        return (carry, alive), rec
    _, rec = jax.lax.scan(step, (carry, jnp.ones((num_envs,), bool)), jax.random.split(k_steps, T))
    return rec

def priors(rec):
    predict, initial = imp._predict_fn(params["imputer"], D, agent._first_layer(params))
    def one(prev_mean, prev_cov, a, first):
        return predict_prior(predict, initial, Belief(prev_mean, prev_cov), a, first)
    f = jax.vmap(jax.vmap(one))
    prior = f(rec["prev_mean"], rec["prev_cov"], rec["prev_action"], rec["is_first"])
    # the model's one-step prediction from the TRUE previous (normalized) state
    prev_clean = jnp.concatenate([rec["clean"][:1], rec["clean"][:-1]], 0)
    truth_prior = f(prev_clean, rec["prev_cov"], rec["prev_action"], rec["is_first"])
    return prior, truth_prior

noise_std = np.sqrt(np.asarray(noise_variance(norm, setting.sigma)))
std_scale = np.asarray(normalization.std(norm))
print(f"env={cfg.env} method={cfg.method} eta={float(setting.eta)} sigma={float(setting.sigma)} which={which}")
print("normalizer std:", np.round(std_scale, 4))
print("noise std (normalized):", np.round(noise_std, 4))
for det in (True, False):
    rec = jax.jit(episode, static_argnums=1)(jax.random.PRNGKey(1), det)
    prior, tprior = jax.jit(priors)(rec)
    rec = jax.tree.map(np.asarray, rec); prior = jax.tree.map(np.asarray, prior); tprior = jax.tree.map(np.asarray, tprior)
    alive = rec["alive"] & ~rec["is_first"]
    s = rec["clean"]
    def zstats(mean, cov, extra_var=0.0):
        var = np.diagonal(cov, axis1=-2, axis2=-1) + extra_var
        z = (s - mean) / np.sqrt(var)
        err = np.abs(s - mean)
        return (np.median(np.abs(z[alive]), 0), np.median(np.sqrt(var)[alive], 0), np.median(err[alive], 0))
    print(f"\n=== {'deterministic' if det else 'sampled'} actions: {alive.sum()} steps, mean length {rec['alive'].sum(0).mean():.0f}")
    for name, (m, c) in {"posterior": (rec["post_mean"], rec["post_cov"]), "prior from belief": (prior.mean, prior.cov),
                         "prior from true state": (tprior.mean, tprior.cov)}.items():
        mz, sd, er = zstats(m, c)
        print(f"{name:24s} med|z| ", " ".join(f"{v:6.2f}" for v in mz))
        print(f"{'':24s} med std ", " ".join(f"{v:6.3f}" for v in sd))
        print(f"{'':24s} med err ", " ".join(f"{v:6.3f}" for v in er))
    # observed-step innovation of the belief prior: (x - mu~) / sqrt(Sigma~ + R)
    obs_ok = alive[..., None] & rec["mask"]
    innov = (rec["obs"] - prior.mean) / np.sqrt(np.diagonal(prior.cov, axis1=-2, axis2=-1) + noise_std**2)
    print(f"{'innovation z², observed':24s} mean    ", " ".join(f"{np.mean(innov[..., i][obs_ok[..., i]]**2):6.2f}" for i in range(D)))
    # z² of the posterior by steps since the component was last observed (0: observed now)
    since = np.zeros_like(rec["mask"], dtype=int)
    run = np.zeros(rec["mask"].shape[1:], int)
    for t in range(T):
        run = np.where(rec["mask"][t] | rec["is_first"][t][:, None], 0, run + 1)
        since[t] = run
    z2 = (s - rec["post_mean"]) ** 2 / np.diagonal(rec["post_cov"], axis1=-2, axis2=-1)
    print("posterior mean z² by steps since last observed (rows: 0,1,2,3,4-7,8+; counts of comp 1):")
    for lo, hi in [(0, 0), (1, 1), (2, 2), (3, 3), (4, 7), (8, 10**6)]:
        sel = alive[..., None] & (since >= lo) & (since <= hi)
        vals = [np.mean(z2[..., i][sel[..., i]]) if sel[..., i].any() else np.nan for i in range(D)]
        print(f"  gap {lo}-{hi if hi < 10**6 else 'inf'}: n={sel[..., 1].sum():5d} ", " ".join(f"{v:7.2f}" for v in vals))
    # Which inputs carry comp c's prior error: the belief with only comp c true, or the truth with only comp c from the belief
    for c in (0, 1, 3):
        predict, initial = imp._predict_fn(params["imputer"], D, agent._first_layer(params))
        prev_clean = np.concatenate([s[:1], s[:-1]], 0)
        prev_belief = rec["prev_mean"]
        hyb_a = prev_belief.copy(); hyb_a[..., c] = prev_clean[..., c]
        hyb_b = prev_clean.copy(); hyb_b[..., c] = prev_belief[..., c]
        f = jax.jit(jax.vmap(jax.vmap(lambda m, cv, a, fst: predict_prior(predict, initial, Belief(m, cv), a, fst))))
        for label, h in (("belief, comp c true", hyb_a), ("truth, comp c belief", hyb_b)):
            pr = f(jnp.asarray(h), rec["prev_cov"], rec["prev_action"], rec["is_first"])
            err = np.abs(s - np.asarray(pr.mean))[..., c][alive]
            print(f"  comp {c}: prior from {label:22s} med err {np.median(err):.3f}")
        e_prev = np.abs(prev_clean - prev_belief)[..., c][alive]
        print(f"  comp {c}: previous belief's own error med {np.median(e_prev):.3f}")
