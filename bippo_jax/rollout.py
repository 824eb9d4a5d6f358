"""Collecting experience: corrupted observations in, actions out, over vmapped environments.

One agent step, for B environments at once:

    s_t (clean, from Brax) ─ corrupt ─> x_t, w_t ─ normalize ─> agent.step ─> a_t ─> env.step

The corrupted observation for the *next* step is drawn right after the env step (its MAR
mask depends on x_t and a_t), and carried as ``pending`` so that the bootstrap value at a
segment's end and the next segment's first step see the very same x_{t+1}, w_{t+1}.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from bippo_jax import corruption, normalization, policy
from bippo_jax.agent import Agent
from bippo_jax.belief import Belief, masked_log_likelihood
from bippo_jax.methods.base import StepInput


@struct.dataclass
class Corruption:
    """The run's corruption setting: η, σ, β and L are array leaves (so they can be vmapped)."""

    eta: jax.Array
    sigma: jax.Array
    mar: corruption.MarCoefficients
    # L of the ``burst`` mechanism, None for the others (no leaf: the state of an ``mcar`` or
    # ``mar`` run keeps the structure it had before ``burst`` existed, and its checkpoints load)
    burst_length: jax.Array | None = None
    mechanism: str = struct.field(pytree_node=False, default="mcar")


class EnvCarry(NamedTuple):
    """Everything carried from one agent step to the next, for B environments."""

    env_state: Any  # Brax State [B]
    raw_obs: jax.Array  # pending x_t [B, D] (raw units, zeros where missing)
    mask: jax.Array  # pending w_t [B, D] bool
    raw_clean: jax.Array  # pending s_t [B, D]
    prev_action: jax.Array  # a_{t−1} [B, A] (zeros at an episode start)
    is_first: jax.Array  # [B] bool
    agent_state: Any  # the imputer's state [B, ...]
    episode_return: jax.Array  # [B] undiscounted return of the running episode


class Transition(NamedTuple):
    """One stored step ([C, L, B, ...] after a rollout)."""

    inp: StepInput  # normalized, as the agent saw it
    raw_obs: jax.Array  # x_t [D], for the normalizer
    raw_clean: jax.Array  # s_t [D], for the oracle's normalizer
    action: jax.Array  # u_t [A]: the sample before clip/tanh (bippo_jax.policy)
    log_prob: jax.Array  # log π_old(a_t | ·)
    value: jax.Array  # V_old
    env_reward: jax.Array  # r_t as the task defines it (the trainer scales it for learning)
    termination: jax.Array  # [] float
    truncation: jax.Array  # [] float
    imputation_sq_error: jax.Array  # mean_i (ŝ_t,i − s_t,i)², normalized units
    belief_fallback: jax.Array  # [] 1.0 where the imputer kept a fallback state (Imputation.fallback)
    # (state, extra) the actor-critic acted on, when kept (``model_epochs`` > 0: the update's
    # actor-critic phase learns on them with the model held fixed); else None
    policy_input: tuple[jax.Array, jax.Array] | None = None
    # the imputer state entering the step, when kept (``refilter=rollout``: the update's
    # model loss reads the rollout's own beliefs instead of re-filtering); else None
    state_before: Any = None


class EpisodeStats(NamedTuple):
    return_sum: jax.Array  # sum of returns of episodes that finished
    count: jax.Array  # how many finished


def noise_variance(norm: normalization.NormStats, sigma: jax.Array) -> jax.Array:
    """diag(Σε) in normalized units: (σ·0.01 / std_i)²."""
    return (corruption.noise_std(sigma) / normalization.std(norm)) ** 2


def fallback_flags(fallback: jax.Array | None, like: jax.Array) -> jax.Array:
    """[B] float: the imputer's fallback flags, or zeros for a method that never falls back."""
    return jnp.zeros(like.shape, jnp.float32) if fallback is None else fallback.astype(jnp.float32)


def draw_observation(key, clean_obs, prev_obs, prev_action, prev_mask, first, setting: Corruption):
    """Samples (x_t, w_t) for B environments from s_t and the previous x, a, w
    (``first`` [B]: x_t starts an episode)."""
    keys = jax.random.split(key, clean_obs.shape[0])

    def one(k, s, x_prev, a_prev, w_prev, is_first):
        p_missing = corruption.missing_probability(
            setting.mechanism, setting.eta, x_prev, a_prev, setting.mar, w_prev, is_first, setting.burst_length
        )
        return corruption.corrupt(k, s, p_missing, setting.sigma)

    return jax.vmap(one)(keys, clean_obs, prev_obs, prev_action, prev_mask, first)


def normalized_observations(norm: normalization.NormStats, raw_obs, mask, raw_clean) -> tuple[jax.Array, jax.Array]:
    """(x_t, s_t) in the normalizer's units, as the agent sees them: x_t's missing slots stay 0."""
    return normalization.normalize(norm, raw_obs, mask), normalization.normalize(norm, raw_clean)


def agent_input(carry: EnvCarry, norm: normalization.NormStats, key: jax.Array) -> StepInput:
    obs, clean_obs = normalized_observations(norm, carry.raw_obs, carry.mask, carry.raw_clean)
    return StepInput(
        obs=obs,
        mask=carry.mask,
        clean_obs=clean_obs,
        prev_action=carry.prev_action,
        is_first=carry.is_first,
        key=jax.random.split(key, carry.mask.shape[0]),
    )


def act(agent: Agent, params, norm, setting: Corruption, carry: EnvCarry, key: jax.Array):
    """The agent's step on the pending observation in every env: (input, new agent state, output)."""
    inp = agent_input(carry, norm, key)
    noise_var = noise_variance(norm, setting.sigma)
    agent_state, out = jax.vmap(agent.step, in_axes=(None, 0, 0, None))(params, carry.agent_state, inp, noise_var)
    return inp, agent_state, out


def reset(env, agent: Agent, params, key, num_envs: int, setting: Corruption) -> EnvCarry:
    k_env, k_obs = jax.random.split(key)
    env_state = env.reset(jax.random.split(k_env, num_envs))
    zeros_obs = jnp.zeros_like(env_state.obs)
    zeros_action = jnp.zeros((num_envs, env.action_size))
    all_first = jnp.ones((num_envs,), bool)
    raw_obs, mask = draw_observation(
        k_obs, env_state.obs, zeros_obs, zeros_action, jnp.ones_like(zeros_obs, bool), all_first, setting
    )
    state = agent.initial_state(params)
    agent_state = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), state)
    return EnvCarry(
        env_state=env_state,
        raw_obs=raw_obs,
        mask=mask,
        raw_clean=env_state.obs,
        prev_action=zeros_action,
        is_first=all_first,
        agent_state=agent_state,
        episode_return=jnp.zeros((num_envs,)),
    )


def env_step(
    env,
    agent: Agent,
    params,
    norm,
    setting: Corruption,
    carry: EnvCarry,
    key,
    deterministic: bool | jax.Array = False,
    keep_policy_input: bool = False,
    keep_state_before: bool = False,
):
    """One agent step in every environment. Returns (carry, (Transition [B], EpisodeStats)).

    ``deterministic`` acts with the policy mean (evaluation) instead of sampling; a traced
    boolean (e.g. vmapped over both modes, so one compiled episode loop serves them) selects
    between the two, drawing the sample from the same key either way.
    ``keep_policy_input`` stores the actor-critic's input in the transition,
    ``keep_state_before`` the imputer state entering the step.
    """
    k_action, k_obs, k_agent = jax.random.split(key, 3)
    inp, agent_state, out = act(agent, params, norm, setting, carry, k_agent)
    dist = policy.distribution(out.loc, out.log_std)
    if isinstance(deterministic, jax.Array):
        sampled, sampled_log_prob = dist.sample_and_log_prob(seed=k_action)
        action = jnp.where(deterministic, out.loc, sampled)
        log_prob = jnp.where(deterministic, dist.log_prob(out.loc), sampled_log_prob)
    elif deterministic:
        action = out.loc
        log_prob = dist.log_prob(action)
    else:
        action, log_prob = dist.sample_and_log_prob(seed=k_action)
    env_action = policy.env_action(agent.actor_critic.policy, action)
    with jax.named_scope("env_step"):
        env_state = env.step(carry.env_state, env_action)

    done = env_state.done.astype(bool)
    truncation = env_state.info["truncation"].astype(jnp.float32)
    termination = env_state.done.astype(jnp.float32) * (1.0 - truncation)
    episode_return = carry.episode_return + env_state.reward
    stats = EpisodeStats(
        return_sum=jnp.sum(jnp.where(done, episode_return, 0.0)), count=jnp.sum(done.astype(jnp.float32))
    )
    prev_obs = jnp.where(done[:, None], 0.0, carry.raw_obs)
    prev_action = jnp.where(done[:, None], 0.0, env_action)
    raw_obs, mask = draw_observation(k_obs, env_state.obs, prev_obs, prev_action, carry.mask, done, setting)

    transition = Transition(
        inp=inp,
        raw_obs=carry.raw_obs,
        raw_clean=carry.raw_clean,
        action=action,
        log_prob=log_prob,
        value=out.value,
        env_reward=env_state.reward,
        termination=termination,
        truncation=truncation,
        imputation_sq_error=jnp.mean((out.imputation.imputed - inp.clean_obs) ** 2, axis=-1),
        belief_fallback=fallback_flags(out.imputation.fallback, done),
        policy_input=(out.imputation.state, out.imputation.extra) if keep_policy_input else None,
        state_before=carry.agent_state if keep_state_before else None,
    )
    new_carry = EnvCarry(
        env_state=env_state,
        raw_obs=raw_obs,
        mask=mask,
        raw_clean=env_state.obs,
        prev_action=prev_action,
        is_first=done,
        agent_state=agent_state,
        episode_return=jnp.where(done, 0.0, episode_return),
    )
    return new_carry, (transition, stats)


@jax.named_scope("rollout")
def rollout(
    env,
    agent: Agent,
    params,
    norm,
    setting: Corruption,
    carry: EnvCarry,
    key,
    num_chunks: int,
    seq_len: int,
    keep_policy_input: bool = False,
    keep_state_before: bool = False,
):
    """num_chunks × seq_len agent steps; records the agent state at each chunk's start
    (and with ``keep_policy_input`` the actor-critic's input at every step, with
    ``keep_state_before`` the imputer state entering every step).

    Returns (carry, transitions [C, L, B, ...], start_states [C, B, ...], EpisodeStats summed).
    """

    keep = dict(keep_policy_input=keep_policy_input, keep_state_before=keep_state_before)

    def step(c, k):
        return env_step(env, agent, params, norm, setting, c, k, **keep)

    def chunk(carry, chunk_key):
        start_state = carry.agent_state
        carry, (transitions, stats) = jax.lax.scan(
            step,
            carry,
            jax.random.split(chunk_key, seq_len),
        )
        return carry, (transitions, start_state, stats)

    carry, (transitions, start_states, stats) = jax.lax.scan(chunk, carry, jax.random.split(key, num_chunks))
    totals = EpisodeStats(return_sum=stats.return_sum.sum(), count=stats.count.sum())
    return carry, transitions, start_states, totals


def bootstrap_value(agent: Agent, params, norm, setting: Corruption, carry: EnvCarry, key: jax.Array) -> jax.Array:
    """V of the pending observation after a segment [B]; the agent state is not advanced."""
    _, _, out = act(agent, params, norm, setting, carry, key)
    return out.value


class EpisodeMetrics(NamedTuple):
    """What ``run_episodes`` measures, per environment over its first episode ([B] each).

    Per-step quantities are averaged over the episode's steps, in normalized units.
    """

    reward: jax.Array  # undiscounted return
    length: jax.Array  # agent steps
    imputation_mse: jax.Array  # mean_t mean_i (ŝ_t,i − s_t,i)²: the state acted on vs the clean state
    # Beliefs only (BI-PPO; NaN for other methods), against the clean state s_t:
    belief_nll: jax.Array  # mean_t −log N(s_t | μ_t, Σ_t) / D
    belief_coverage: jax.Array  # fraction of (t, i) with |s_t,i − μ_t,i| ≤ 2 √Σ_t,ii
    # median_t of the same per-step NLL: the mean can be dominated by a few steps where the
    # belief is far too confident (CPU Hopper runs had means in the thousands per dimension);
    # the median shows the typical step
    belief_nll_median: jax.Array
    # fraction of steps whose Σ_t is not numerically positive definite, so N(s_t | μ_t, Σ_t)
    # has no finite density (a noiseless observation leaves Σ_t ≈ 0 on the observed block,
    # which float32 rounding can tip below zero). The NLL's mean and median leave these steps
    # out; 1 means no step had a density (the NLL is then NaN).
    belief_nll_invalid: jax.Array


def belief_calibration(belief: Belief, clean: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(−log N(s | μ, Σ) / D, fraction of components inside μ ± 2√diag Σ) for one belief."""
    dim = clean.shape[-1]
    nll = -masked_log_likelihood(clean, jnp.ones((dim,), bool), belief.mean, belief.cov) / dim
    inside = jnp.abs(clean - belief.mean) <= 2.0 * jnp.sqrt(jnp.maximum(jnp.diagonal(belief.cov), 0.0))
    return nll, jnp.mean(inside.astype(jnp.float32))


def run_episodes(
    env,
    agent: Agent,
    params,
    norm,
    setting: Corruption,
    key,
    num_envs: int,
    episode_length: int,
    deterministic: bool | jax.Array,
    belief_stats: bool = False,
) -> EpisodeMetrics:
    """One full episode in each of ``num_envs`` fresh environments under ``setting``.

    Each environment counts its first episode only (as Brax's evaluator does), so short
    failed episodes are not over-represented the way they are in the returns of training
    episodes that happen to finish within an update. ``deterministic`` acts with the policy
    mean. ``belief_stats`` (static) also scores the agent's belief against s_t, when its
    state is a ``Belief``; it costs a Cholesky factorization per step and env, and keeps
    every step's NLL ([episode_length, B]), from which its mean, median and the share of
    steps without a density are read.
    """
    k_reset, k_steps = jax.random.split(key)
    carry = reset(env, agent, params, k_reset, num_envs, setting)
    with_beliefs = belief_stats and isinstance(carry.agent_state, Belief)
    zeros = jnp.zeros((num_envs,))
    # Steps after an env's first episode ended (those never run too), and steps whose belief
    # has no density, stay NaN: the NLL's statistics skip them.
    nll_steps = jnp.full((episode_length if with_beliefs else 0, num_envs), jnp.nan)

    step_keys = jax.random.split(k_steps, episode_length)

    def step(state):
        t, carry, alive, sums, nll_steps = state
        carry, (transition, _) = env_step(env, agent, params, norm, setting, carry, step_keys[t], deterministic)
        coverage = zeros
        if with_beliefs:
            nll, coverage = jax.vmap(belief_calibration)(carry.agent_state, transition.inp.clean_obs)
            nll_steps = nll_steps.at[t].set(jnp.where(alive > 0, nll, jnp.nan))
        increments = (transition.env_reward, jnp.ones_like(zeros), transition.imputation_sq_error, coverage)
        sums = accumulate_alive(sums, increments, alive)
        alive = alive * (1.0 - (transition.termination + transition.truncation > 0))
        return t + 1, carry, alive, sums, nll_steps

    def running(state):
        t, _, alive, _, _ = state
        return (t < episode_length) & jnp.any(alive > 0)

    # Stop once every first episode has ended: later steps would add alive·x = 0, so the
    # sums equal those of all episode_length steps, and failing policies (a hopper falls in
    # tens of steps) are evaluated in tens of steps. Under vmap the loop runs until the
    # last batch member is done.
    init = (jnp.int32(0), carry, jnp.ones((num_envs,)), (zeros,) * 4, nll_steps)
    _, _, _, sums, nll_steps = jax.lax.while_loop(running, step, init)
    reward, length, sq_error, coverage = sums
    per_step = lambda total: total / jnp.maximum(length, 1.0)  # noqa: E731
    missing = jnp.full((num_envs,), jnp.nan)
    if not with_beliefs:
        return EpisodeMetrics(
            reward=reward,
            length=length,
            imputation_mse=per_step(sq_error),
            belief_nll=missing,
            belief_coverage=missing,
            belief_nll_median=missing,
            belief_nll_invalid=missing,
        )
    scored = jnp.sum(jnp.isfinite(nll_steps), axis=0)  # the first episode's steps that had a density
    return EpisodeMetrics(
        reward=reward,
        length=length,
        imputation_mse=per_step(sq_error),
        belief_nll=jnp.nanmean(nll_steps, axis=0),  # NaN where no step had a density
        belief_coverage=per_step(coverage),
        belief_nll_median=jnp.nanmedian(nll_steps, axis=0),
        belief_nll_invalid=per_step(length - scored),
    )


def accumulate_alive(sums: tuple, increments: tuple, alive: jax.Array) -> tuple:
    """sums + increments where ``alive`` (> 0), sums unchanged elsewhere.

    A selection, not ``alive · x``: an environment whose first episode has ended keeps
    stepping (auto-reset) until the last one ends, and a NaN or inf it meets then
    (0 · NaN = NaN) must not reach the episode it already finished.
    """
    return tuple(total + jnp.where(alive > 0, x, 0.0) for total, x in zip(sums, increments, strict=True))


def evaluate(
    env,
    agent: Agent,
    params,
    norm,
    setting: Corruption,
    key,
    num_envs: int,
    episode_length: int,
    deterministic: bool,
) -> jax.Array:
    """Mean undiscounted return of one full episode in each of ``num_envs`` fresh environments
    (``run_episodes``; the trainer's periodic evaluation)."""
    episodes = run_episodes(env, agent, params, norm, setting, key, num_envs, episode_length, deterministic)
    return jnp.mean(episodes.reward)
