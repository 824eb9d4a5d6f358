"""Why BI's belief can miss exact observations in the clean setting (Swimmer, lr 3e-4, 819,200 steps).

    python experiments/results/cpu_swimmer_clean_belief/clean_belief.py STATE_DIR/swimmer_bi RUN [EPISODES]

STATE_DIR is the ``--state`` folder of the sweep in this folder's README. Takes run RUN's best
parameters from the saved grid state, records EPISODES clean episodes (keys 0, 1, ...), re-runs
each one's filter to get every prior Σ̃_t, and compares the posterior's miss x − μ with what the
jittered update predicts: along an eigenvector of Σ̃_t with eigenvalue λ the update keeps
out jitter / (λ + jitter) of the innovation (σ = 0: the jitter is the only noise)."""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import checkpoint
from bippo_jax.belief import filter_sequence, update_jitter
from bippo_jax.config import make_config
from bippo_jax.evaluate import make_protocol, record_episode
from bippo_jax.rollout import noise_variance
from experiments.sweep import grid_inputs, program_overrides, settings_for

state_dir, run_index = sys.argv[1], int(sys.argv[2])
num_episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 1
overrides = program_overrides("gpu", "swimmer", "bi", 819200, {"learning_rate": 3e-4})
settings = settings_for("bi", [0.0, 0.3], [1.0], clean=True)
grid, (keys, etas, sigmas) = grid_inputs(0, settings, 2)
print("run", run_index, "(eta, sigma, seed) =", grid[run_index])
config = make_config({**overrides, "eta": grid[run_index][0], "sigma": grid[run_index][1]})
protocol = make_protocol(config, 10)
carry_shape = jax.eval_shape(jax.vmap(protocol.init), keys, etas, sigmas)
carry, _, _ = checkpoint.restore(checkpoint.find(state_dir, "latest").path, carry_shape)
best, setting = jax.tree.map(lambda x: x[run_index], (carry.best, carry.state.setting))
print("best eval", float(best.eval_return), "after update", int(best.update))
env, agent = protocol.env, protocol.agent
noise_var = noise_variance(best.norm, setting.sigma)
predict, initial = agent.imputer.predict_fn(
    best.params["imputer"], carry_shape.state.norm.mean.shape[-1], agent.first_layer_fn(best.params)
)
for episode_key in range(num_episodes):
    trace = record_episode(
        env, agent, best.params, best.norm, setting, jax.random.PRNGKey(episode_key), config.episode_length
    )
    inp = trace.inputs
    dim = inp.obs.shape[-1]
    start = agent.imputer.initial_state(best.params["imputer"], dim, None)
    _, (post, prior, _) = filter_sequence(
        predict, initial, start, inp.obs, inp.mask, inp.prev_action, inp.is_first, jnp.diag(noise_var)
    )
    obs, clean = np.asarray(inp.obs, np.float64), np.asarray(inp.clean_obs, np.float64)
    mu, prior_mean, prior_cov = (np.asarray(a, np.float64) for a in (post.mean, prior.mean, prior.cov))
    alive = np.asarray(trace.alive)
    # the filter's own jitter at each step (σ = 0: diag(Σ̃ + Σε) = diag(Σ̃), everything observed)
    m = np.asarray(inp.mask, np.float32)
    jitters = np.asarray(
        jax.vmap(update_jitter)(m * jnp.diagonal(prior.cov + jnp.diag(noise_var), axis1=1, axis2=2), m)
    )
    lam_over_jitter, missed_seen, missed_predicted = [], [], []
    for t in np.nonzero(alive)[0]:
        jitter = float(jitters[t])
        lam, vec = np.linalg.eigh(prior_cov[t])
        innovation = vec.T @ (obs[t] - prior_mean[t])
        lam_over_jitter.append(lam[0] / jitter)
        missed_seen.append(np.sum((vec.T @ (obs[t] - mu[t])) ** 2))
        missed_predicted.append(np.sum((innovation * jitter / (lam + jitter)) ** 2))
    lam_over_jitter, seen, predicted = map(np.asarray, (lam_over_jitter, missed_seen, missed_predicted))
    print(
        f"--- episode key {episode_key}: {alive.sum()} steps, all observed {bool(np.asarray(inp.mask).all())}, "
        f"noise var {float(np.max(noise_var)):.1e}, max |x - s| {np.abs(obs - clean).max():.1e}"
    )
    print(f"  posterior MSE (normalized units) {np.mean((mu - clean)[alive] ** 2):.3e}")
    print(
        f"  smallest eigenvalue of prior / jitter: median {np.median(lam_over_jitter):.2e}, "
        f"min {lam_over_jitter.min():.2e}; steps below 1: {np.mean(lam_over_jitter < 1):.3f}"
    )
    print(
        f"  |x - mu|^2 per step: seen {seen.mean():.3e}, predicted by jitter/(lam+jitter) {predicted.mean():.3e}; "
        f"log-correlation {np.corrcoef(np.log(seen + 1e-30), np.log(predicted + 1e-30))[0, 1]:.3f}"
    )
