"""Where the NaN belief NLL means of session 16's Hopper `bi` runs can come from (CPU).

An untrained BI-PPO agent on Hopper (falls within tens of steps, so most envs' first
episodes end early and the envs step on after auto-reset) under η = 0, σ = 0 and
η = 0.1, σ = 0.1: every step's −log N(s_t | μ_t, Σ_t) / D, split into the steps of each env's
first episode ("alive") and those after it, and the NaN counts of each. Before the fix in
``rollout.run_episodes`` a NaN at either kind of step made the episode's mean NaN (0 · NaN).

    python experiments/results/sweep_hopper_h100_v2/nan_diag.py > experiments/results/sweep_hopper_h100_v2/nan_diag.txt
"""

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax.config import make_config
from bippo_jax.rollout import belief_calibration, env_step, reset
from bippo_jax.train import make_trainer

NUM_ENVS, LENGTH = 32, 200
sizes = {"num_envs": 4, "unroll_length": 8, "seq_len": 8, "num_minibatches": 1}  # untrained: sizes only shape init
config = make_config({"env": "hopper", "method": "bi", "preset": "paper"} | sizes)
trainer = make_trainer(config)
env, agent = trainer.env, trainer.agent


def per_step(params, norm, setting, key):
    k_reset, k_steps = jax.random.split(key)
    carry = reset(env, agent, params, k_reset, NUM_ENVS, setting)

    def step(loop, k):
        carry, alive = loop
        carry, (transition, _) = env_step(env, agent, params, norm, setting, carry, k, True)
        nll, _ = jax.vmap(belief_calibration)(carry.agent_state, transition.inp.clean_obs)
        eig = jnp.linalg.eigvalsh(carry.agent_state.cov).min(axis=-1)
        done = transition.termination + transition.truncation > 0
        return (carry, alive & ~done), (nll, alive, eig)

    return jax.lax.scan(step, (carry, jnp.ones((NUM_ENVS,), bool)), jax.random.split(k_steps, LENGTH))[1]


program = jax.jit(per_step)
print(f"hopper, untrained bi, {NUM_ENVS} envs x {LENGTH} steps, jax {jax.__version__} on {jax.devices()[0].platform}")
for eta, sigma in ((0.0, 0.0), (0.1, 0.1), (0.3, 1.0)):
    state = trainer.init(jax.random.PRNGKey(0), eta, sigma)
    nll, alive, eig = map(np.asarray, program(state.params, state.norm, state.setting, jax.random.PRNGKey(1)))
    bad = ~np.isfinite(nll)
    print(
        f"eta {eta} sigma {sigma}: first-episode steps {alive.sum()}, NaN there {(bad & alive).sum()}; "
        f"steps after {(~alive).sum()}, NaN there {(bad & ~alive).sum()}; "
        f"min eigenvalue of Σ_t: alive {eig[alive].min():.3g}, after {eig[~alive].min():.3g}; "
        f"median NLL (alive, finite) {np.median(nll[alive & ~bad]) if (alive & ~bad).any() else float('nan'):.3g}"
    )
