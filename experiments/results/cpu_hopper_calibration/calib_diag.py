"""Per-component calibration of a BI-PPO run's belief (the analysis behind README.md).

    PYTHONPATH=. python experiments/results/cpu_hopper_calibration/calib_diag.py RUN_DIR latest 16

Runs ENVS episodes with the deterministic policy and ENVS with sampled actions and prints,
per component and in normalized units:
- the posterior b_t, the prior b̃_t from the previous belief, and the prior from the *true*
  previous state (the model's one-step error): median |z|, median std, median error;
- the observed innovations' mean z²;
- the posterior's z² by steps since the component was last observed;
- for components 0, 1, 3, which input carries the prior's error.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import normalization
from bippo_jax.belief import Belief, predict_prior
from bippo_jax.envs import make_env
from bippo_jax.inference import load_run
from bippo_jax.rollout import env_step, noise_variance, reset

GAPS = [(0, 0), (1, 1), (2, 2), (3, 3), (4, 7), (8, 10**6)]


def record(env, run, num_envs: int, key, deterministic: bool) -> dict[str, np.ndarray]:
    """Every step of num_envs episodes: clean state, inputs, previous and new belief."""
    agent, params, norm, setting = run.agent, run.params, run.norm, run.setting

    def episode(key):
        k_reset, k_steps = jax.random.split(key)
        carry = reset(env, agent, params, k_reset, num_envs, setting)

        def step(state, k):
            carry, alive = state
            previous = carry.agent_state
            carry, (tr, _) = env_step(env, agent, params, norm, setting, carry, k, deterministic=deterministic)
            rec = dict(
                clean=normalization.normalize(norm, tr.raw_clean),
                obs=tr.inp.obs,
                mask=tr.inp.mask,
                prev_action=tr.inp.prev_action,
                is_first=tr.inp.is_first,
                post_mean=carry.agent_state.mean,
                post_cov=carry.agent_state.cov,
                prev_mean=previous.mean,
                prev_cov=previous.cov,
                alive=alive,
            )
            alive = alive & ~(tr.termination + tr.truncation > 0)
            return (carry, alive), rec

        start = (carry, jnp.ones((num_envs,), bool))
        return jax.lax.scan(step, start, jax.random.split(k_steps, run.config.episode_length))[1]

    return jax.tree.map(np.asarray, jax.jit(episode)(key))


def main(run_dir: str, which: str, num_envs: int) -> None:
    run = load_run(run_dir, which)
    config, agent, params = run.config, run.agent, run.params
    env = make_env(config.env, config.resolved_backend, config.episode_length, config.action_repeat)
    dim = agent.obs_dim
    predict, initial = agent.imputer.predict_fn(params["imputer"], dim, agent.first_layer_fn(params))
    prior_of = jax.jit(
        jax.vmap(jax.vmap(lambda m, c, a, first: predict_prior(predict, initial, Belief(m, c), a, first)))
    )
    noise_std = np.sqrt(np.asarray(noise_variance(run.norm, run.setting.sigma)))
    print(f"env={config.env} method={config.method} eta={float(run.setting.eta)} sigma={float(run.setting.sigma)}")
    print("normalizer std:", np.round(np.asarray(normalization.std(run.norm)), 4))
    print("noise std (normalized):", np.round(noise_std, 4))

    for deterministic in (True, False):
        rec = record(env, run, num_envs, jax.random.PRNGKey(1), deterministic)
        s, alive = rec["clean"], rec["alive"] & ~rec["is_first"]
        prev_clean = np.concatenate([s[:1], s[:-1]], 0)
        args = (rec["prev_cov"], rec["prev_action"], rec["is_first"])
        prior = jax.tree.map(np.asarray, prior_of(rec["prev_mean"], *args))
        from_truth = jax.tree.map(np.asarray, prior_of(prev_clean, *args))
        print(f"\n=== {'deterministic' if deterministic else 'sampled'} actions: {alive.sum()} steps")
        beliefs = {
            "posterior": (rec["post_mean"], rec["post_cov"]),
            "prior from belief": (prior.mean, prior.cov),
            "prior from true state": (from_truth.mean, from_truth.cov),
        }
        for name, (mean, cov) in beliefs.items():
            std = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
            err = np.abs(s - mean)
            for label, values in (("med|z| ", err / std), ("med std", std), ("med err", err)):
                row = " ".join(f"{v:6.3f}" for v in np.median(values[alive], 0))
                print(f"{name if label == 'med|z| ' else '':24s} {label} {row}")
        observed = alive[..., None] & rec["mask"]
        innovation = (rec["obs"] - prior.mean) ** 2 / (np.diagonal(prior.cov, axis1=-2, axis2=-1) + noise_std**2)
        row = " ".join(f"{np.mean(innovation[..., i][observed[..., i]]):6.2f}" for i in range(dim))
        print(f"{'innovation z², observed':24s} mean    {row}")

        since = np.zeros(rec["mask"].shape, int)  # steps since each component was last observed
        count = np.zeros(rec["mask"].shape[1:], int)
        for t in range(len(s)):
            count = np.where(rec["mask"][t] | rec["is_first"][t][:, None], 0, count + 1)
            since[t] = count
        z2 = (s - rec["post_mean"]) ** 2 / np.diagonal(rec["post_cov"], axis1=-2, axis2=-1)
        print("posterior mean z² by steps since last observed (n: steps of component 1):")
        for lo, hi in GAPS:
            chosen = alive[..., None] & (since >= lo) & (since <= hi)
            values = [np.mean(z2[..., i][chosen[..., i]]) if chosen[..., i].any() else np.nan for i in range(dim)]
            print(
                f"  gap {lo}-{hi if hi < 10**6 else 'inf'}: n={chosen[..., 1].sum():5d} ",
                " ".join(f"{v:7.2f}" for v in values),
            )

        for c in (0, 1, 3):  # which input carries component c's prior error
            only_c_true = rec["prev_mean"].copy()
            only_c_true[..., c] = prev_clean[..., c]
            only_c_belief = prev_clean.copy()
            only_c_belief[..., c] = rec["prev_mean"][..., c]
            for label, start in (("belief, comp c true", only_c_true), ("truth, comp c belief", only_c_belief)):
                mean = np.asarray(prior_of(jnp.asarray(start), *args).mean)
                print(f"  comp {c}: prior from {label:22s} med err {np.median(np.abs(s - mean)[..., c][alive]):.3f}")
            own = np.median(np.abs(prev_clean - rec["prev_mean"])[..., c][alive])
            print(f"  comp {c}: previous belief's own error med {own:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 16)
