"""Every MJX task: the kinematic reset against Brax's full reset (reset obs, reward, metrics,
then 8 steps under the same random actions). tests/test_envs.py checks three of them in CI;
this checks all, once.   PYTHONPATH=$PWD python benchmarks/results/kinematic-reset-cpu-2026-12-22/all_tasks_check.py
"""

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import envs

NUM_ENVS, NUM_STEPS = 4, 8
for name in envs.BRAX_NAMES:
    if envs.default_backend(name) != "mjx":
        continue
    kinematic = envs.make_env(name)
    full = envs.make_env(name, kinematic_reset=False)
    keys = jax.random.key_data(jax.random.split(jax.random.key(0), NUM_ENVS))
    actions = jax.random.uniform(jax.random.key(1), (NUM_STEPS, NUM_ENVS, kinematic.action_size), minval=-1, maxval=1)

    @jax.jit
    def run(keys, actions, kinematic=kinematic, full=full):
        a, b = kinematic.reset(keys), full.reset(keys)
        both = jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)

        def step(state, action):
            state = kinematic.step(state, jnp.concatenate([action, action]))
            return state, (state.obs, state.reward, state.done)

        return a, b, jax.lax.scan(step, both, actions)[1]

    a, b, (obs, reward, done) = run(keys, actions)
    reset_obs = float(jnp.max(jnp.abs(a.obs - b.obs)))
    metrics_equal = all(bool(jnp.array_equal(a.metrics[k], b.metrics[k])) for k in b.metrics)
    step_obs = float(jnp.max(jnp.abs(obs[:, :NUM_ENVS] - obs[:, NUM_ENVS:])))
    step_reward = float(jnp.max(jnp.abs(reward[:, :NUM_ENVS] - reward[:, NUM_ENVS:])))
    reward_equal = bool(jnp.array_equal(a.reward, b.reward))
    done_equal = bool(jnp.array_equal(done[:, :NUM_ENVS], done[:, NUM_ENVS:]))
    print(
        f"{name:26s} D={a.obs.shape[-1]:3d}  reset obs max|Δ| {reset_obs:.1e}  reward equal {reward_equal}"
        f"  metrics equal {metrics_equal}  {NUM_STEPS} steps: obs max|Δ| {step_obs:.1e},"
        f" reward max|Δ| {step_reward:.1e}, done equal {done_equal}  finite {bool(np.isfinite(obs).all())}",
        flush=True,
    )
