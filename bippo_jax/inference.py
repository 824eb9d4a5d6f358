"""A trained policy for inference, without the training script: ``load_policy(run_dir)``.

    policy_fn, state = bippo_jax.load_policy("runs/ant-bi-mar-eta0.3-sigma1-...")
    action, state = policy_fn(obs, mask, state)      # one environment; jit and vmap freely

``obs`` [D] is the corrupted observation in the task's own units with zeros (or anything) in
missing slots, ``mask`` [D] is True where observed. The policy normalizes with the saved
normalizer statistics, runs the method's imputer (BI-PPO: the belief filter with the
learned transition model) and the actor, and returns the deterministic action (the policy
mean, clipped to [−1, 1] or squashed by tanh as the run's ``policy`` does). ``state``
carries the imputer's state (belief, last observed values, LSTM state, ...), the previous
action and a PRNG key (for methods that draw, e.g. BMI's imputations); start every
episode from the returned initial state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from bippo_jax import checkpoint, normalization, policy
from bippo_jax.agent import Agent
from bippo_jax.config import Config, ConfigError, saved_config
from bippo_jax.methods.base import StepInput
from bippo_jax.rollout import Corruption, noise_variance


class PolicyState(NamedTuple):
    """What one environment's policy carries from step to step."""

    imputer: Any  # the method's state (BI-PPO: Belief(mean, cov) in normalized units)
    prev_action: jax.Array  # a_{t−1} [A] as sent to the environment (zeros at an episode start)
    is_first: jax.Array  # [] bool: the next observation is an episode's first
    key: jax.Array  # PRNG key of the next step's draws (methods that sample, e.g. BMI)


PolicyFn = Callable[[jax.Array, jax.Array, PolicyState], tuple[jax.Array, PolicyState]]


class TrainedRun(NamedTuple):
    """One seed of a saved run: its config, agent and what it learned."""

    config: Config
    agent: Agent
    params: Any
    norm: normalization.NormStats  # the observation normalizer's statistics
    setting: Corruption  # the corruption it was trained under (η, σ, MAR coefficients β)
    checkpoint: checkpoint.CheckpointInfo


def load_run(run_dir: str, which: str = "latest", seed_index: int = 0) -> TrainedRun:
    """Seed ``seed_index`` of the ``which`` checkpoint (``latest``, ``best`` or an update
    number) of a run folder; checksums are verified (CheckpointError if corrupted;
    ConfigError for a seed_index the run does not have)."""
    from bippo_jax.runner import program_config, programs  # the trainer's pieces, not its host loop

    info = checkpoint.find(run_dir, which)
    config = saved_config(checkpoint.read_meta(info.path)["config"])
    if not 0 <= seed_index < config.num_seeds:
        raise ConfigError(
            f"seed_index={seed_index}: the run has {config.num_seeds} seed(s); use 0..{config.num_seeds - 1}"
        )
    program = programs(program_config(config))
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds)
    trained, _, _ = checkpoint.restore(info.path, jax.eval_shape(program.init, keys))
    params, norm, setting = jax.tree.map(lambda x: x[seed_index], (trained.params, trained.norm, trained.setting))
    return TrainedRun(config, program.agent, params, norm, setting, info)


def load_policy(
    run_dir: str, which: str = "latest", seed_index: int = 0, key: jax.Array | None = None
) -> tuple[PolicyFn, PolicyState]:
    """``(policy_fn, initial_state)`` from the ``which`` checkpoint (``latest``, ``best`` or an
    update number) of a run folder, for seed ``seed_index`` of a multi-seed run; ``key``
    (default ``PRNGKey(0)``) seeds the draws of methods that sample.

    ``policy_fn(obs [D], mask [D], state) -> (action [A], state)`` is pure and jittable. The
    checkpoint's checksums are verified (CheckpointError if it is corrupted).
    """
    run = load_run(run_dir, which, seed_index)
    agent, params, norm = run.agent, run.params, run.norm
    noise_var = noise_variance(norm, run.setting.sigma)

    def policy_fn(obs: jax.Array, mask: jax.Array, state: PolicyState) -> tuple[jax.Array, PolicyState]:
        mask = jnp.asarray(mask, bool)
        k_step, k_next = jax.random.split(state.key)
        inp = StepInput(
            obs=normalization.normalize(norm, obs, mask),
            mask=mask,
            clean_obs=normalization.normalize(norm, obs),  # only the oracle `ppo` reads it: give it s_t
            prev_action=state.prev_action,
            is_first=state.is_first,
            key=k_step,
        )
        imputer_state, out = agent.step(params, state.imputer, inp, noise_var)
        action = policy.env_action(agent.actor_critic.policy, out.loc)
        return action, PolicyState(imputer=imputer_state, prev_action=action, is_first=jnp.array(False), key=k_next)

    initial = PolicyState(
        imputer=agent.initial_state(params),
        prev_action=jnp.zeros((agent.action_dim,)),
        is_first=jnp.array(True),
        key=jax.random.PRNGKey(0) if key is None else key,
    )
    return policy_fn, initial
