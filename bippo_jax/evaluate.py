"""Evaluating trained policies: the paper's protocol, test-time corruption, execution time.

The paper's protocol (§Experiments): evaluate periodically during training, keep the model
with the best evaluation reward, then execute it for 10 episodes and report the episode
reward, the imputed state's precision and the execution time. Here:

* ``execute`` runs deterministic episodes (the policy mean) under any corruption setting —
  which may differ from the training one (train η = 0.3, test η ∈ {0, …, 0.9}) — and
  reports per episode the reward, the imputation MSE between the state the agent acted on
  (belief mean, imputed state, …) and the clean state, and for beliefs their calibration
  against the clean state (NLL, fraction inside ±2σ). Pure and jittable; vmap it over
  settings.
* ``make_protocol(config)`` is the whole protocol as one jitted program,
  ``Protocol.run(key, eta, sigma)``: training (the very updates of ``make_train``), the best
  parameters by evaluation return kept inside the program, and their execution. vmap it
  over seeds and settings: one compile trains and evaluates a whole grid. Its stages
  (``init``, ``chunk``, ``finish``) make the same program a host loop over chunks of
  ``eval_every`` updates, which can save its carry between chunks and resume from it.
* ``time_execution`` measures seconds per episode for one environment (agent and env, and
  the agent alone over the episode's inputs: the paper's "model run time").
* ``record_episode`` keeps one episode step by step (true state, observations, belief).
* ``evaluate_run(run_dir)`` and ``python -m bippo_jax.evaluate RUN_DIR eta=0,0.3,0.6`` do
  this for a saved run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import envs, normalization
from bippo_jax.agent import Agent
from bippo_jax.belief import Belief
from bippo_jax.config import Config, ConfigError, check_burst_length, check_corruption, check_value, parse_overrides
from bippo_jax.rollout import (
    Corruption,
    EpisodeMetrics,
    env_step,
    evaluate,
    noise_variance,
    reset,
    run_episodes,
)
from bippo_jax.train import TrainState, jit_one_signature, make_trainer, raw_key, scan_updates


def execute(
    env,
    agent: Agent,
    params,
    norm,
    setting: Corruption,
    key,
    num_episodes: int,
    episode_length: int,
    deterministic: bool | jax.Array = True,
) -> EpisodeMetrics:
    """``num_episodes`` episodes (one per fresh env, in parallel) under ``setting``, with the
    belief's calibration when the agent has one. Returns EpisodeMetrics [num_episodes].

    ``deterministic`` (the protocol's default) acts with the policy mean; False samples, as
    training does. The two visit different states: on Ant the mean action nearly stands
    still, which the transition model never saw in training (``experiments.model_check``),
    so imputation is scored on states the model was trained on only when sampling.
    """
    key = raw_key(key)
    return run_episodes(
        env, agent, params, norm, setting, key, num_episodes, episode_length, deterministic, belief_stats=True
    )


def with_setting(setting: Corruption, eta=None, sigma=None, mechanism=None, burst_length=None) -> Corruption:
    """The same corruption (MAR coefficients β) at another η, σ, mechanism and/or L; the
    mechanism is static (a program per mechanism), η, σ and L can be traced."""
    eta = setting.eta if eta is None else jnp.asarray(eta, jnp.float32)
    sigma = setting.sigma if sigma is None else jnp.asarray(sigma, jnp.float32)
    mechanism = setting.mechanism if mechanism is None else mechanism
    if mechanism != "burst":
        burst_length = None
    elif burst_length is None:
        burst_length = setting.burst_length
        if burst_length is None:
            raise ConfigError("mechanism=burst needs a burst length: give burst_length=")
    else:
        burst_length = jnp.asarray(burst_length, jnp.float32)
    return setting.replace(eta=eta, sigma=sigma, mechanism=mechanism, burst_length=burst_length)


# ---- the paper's protocol: train, keep the best, execute it ---------------------------------


class Snapshot(NamedTuple):
    """The parameters worth keeping, with what they scored."""

    params: Any
    norm: normalization.NormStats
    eval_return: jax.Array  # [] the evaluation return that made them the best
    update: jax.Array  # [] int32, the update after which they were evaluated


class TestSetting(NamedTuple):
    """One corruption a trained policy is executed under (η or σ None: the run's own)."""

    __test__ = False  # not a pytest class, though its name starts with Test

    mechanism: str
    eta: float | None
    sigma: float | None
    burst_length: float | None  # L for ``burst``; None for the other mechanisms


def settings_grid(
    config: Config,
    etas: Sequence[float] | None = None,
    sigmas: Sequence[float] | None = None,
    mechanisms: Sequence[str] | None = None,
    burst_lengths: Sequence[float] | None = None,
) -> list[TestSetting]:
    """mechanisms × η × σ (× L for ``burst``), each defaulting to the run's own; ConfigError
    naming the key on a value that is not allowed, or on ``burst`` without a burst length."""
    etas = [config.eta] if etas is None else list(etas)
    sigmas = [config.sigma] if sigmas is None else list(sigmas)
    mechanisms = [config.mechanism] if mechanisms is None else list(mechanisms)
    if burst_lengths is None:
        burst_lengths = [config.burst_length] if config.mechanism == "burst" else None
    if "burst" in mechanisms and burst_lengths is None:
        raise ConfigError(f"mechanism=burst: the run trained under {config.mechanism}; give burst_length=, e.g. 1,5,20")
    for length in burst_lengths or []:
        check_burst_length("burst", length)
    settings = []
    for mechanism in mechanisms:
        lengths = burst_lengths if mechanism == "burst" else [None]
        for eta, sigma, length in itertools.product(etas, sigmas, lengths):
            settings.append(TestSetting(mechanism, eta, sigma, length))
    for test in settings:
        check_test_setting(test)
    return settings


def check_test_setting(test: TestSetting) -> None:
    """ConfigError naming the field of ``test`` that is not allowed."""
    check_value("mechanism", test.mechanism)
    check_corruption([] if test.eta is None else [test.eta], [] if test.sigma is None else [test.sigma])
    if test.mechanism == "burst":
        if test.burst_length is None:
            raise ConfigError(f"{test}: mechanism=burst needs a burst length")
        check_burst_length("burst", test.burst_length)
    elif test.burst_length is not None:
        raise ConfigError(f"{test}: burst_length={test.burst_length:g} belongs to mechanism=burst")


def as_burst(test: TestSetting) -> tuple[str, float]:
    """(the mechanism that draws ``test``'s masks, L): ``mcar`` is ``burst`` with L = 1 and
    ``dead`` is ``burst`` with L = ∞, each draw for draw (P(w = 0) = (1 − 1/L)·[w_{t−1} = 0]
    + η/L is then exactly η, or exactly the previous mask), so one compiled episode loop
    executes all three; ``mar`` stays itself (L unread)."""
    if test.mechanism == "mcar":
        return "burst", 1.0
    if test.mechanism == "dead":
        return "burst", math.inf
    if test.mechanism == "burst":
        return "burst", test.burst_length
    return test.mechanism, 1.0


def run_grouped(settings: Sequence[TestSetting], run_group, own_eta=None, own_sigma=None) -> list:
    """``run_group(mechanism, η [G], σ [G], L [G])`` once per mechanism that draws the masks
    (``as_burst``), over that group's settings; returns each setting's slice, in order. None
    takes the run's own η or σ."""

    def column(values, own):
        return jnp.stack([own if v is None else jnp.float32(v) for v in values])

    forms = [as_burst(t) for t in settings]
    out: dict[int, Any] = {}
    for mechanism in dict.fromkeys(m for m, _ in forms):
        indices = [i for i, (m, _) in enumerate(forms) if m == mechanism]
        etas = column([settings[i].eta for i in indices], own_eta)
        sigmas = column([settings[i].sigma for i in indices], own_sigma)
        lengths = jnp.asarray([forms[i][1] for i in indices], jnp.float32)
        group = run_group(mechanism, etas, sigmas, lengths)
        out.update({i: jax.tree.map(lambda x, j=j: x[j], group) for j, i in enumerate(indices)})
    return [out[i] for i in range(len(settings))]


class ProtocolResult(NamedTuple):
    state: TrainState  # the final training state
    metrics: dict[str, jax.Array]  # the trainer's metrics, each [num_updates] (no eval_return)
    eval_returns: jax.Array  # [E] the evaluation after each chunk of eval_every updates
    eval_updates: jax.Array  # [E] int32, the update each evaluation followed
    best: Snapshot
    episodes: EpisodeMetrics  # the best parameters executed: [num_episodes] each
    # The same parameters executed with sampled actions, [sampled_episodes] each (None unless
    # asked): the states training visits, where a learned model's imputation is scored on
    # what it trained on (with the mean action an agent may visit states it never saw).
    sampled_episodes: EpisodeMetrics | None = None
    # The same parameters executed under each of the protocol's test settings, in their
    # order, [num_episodes] each (empty unless asked)
    tests: tuple[EpisodeMetrics, ...] = ()


# How the protocol scores parameters: each chunk's by evaluation episodes or by its updates'
# mean training return, or every update's by its own training return (the paper's rule).
SELECT_BY = ("evaluation", "training", "update")


def _keep_better(best: Snapshot, candidate: Snapshot) -> Snapshot:
    """The candidate if its evaluation beats the best so far (ties keep the earlier)."""
    better = candidate.eval_return > best.eval_return
    return jax.tree.map(lambda new, old: jnp.where(better, new, old), candidate, best)


class ProtocolCarry(NamedTuple):
    """What the protocol carries from one chunk of training to the next."""

    state: TrainState
    best: Snapshot


class ChunkRecord(NamedTuple):
    """One chunk's trace: its updates' metrics and the evaluation after it."""

    metrics: dict[str, jax.Array]  # each [updates in the chunk]
    eval_return: jax.Array  # []
    eval_update: jax.Array  # [] int32


class Protocol(NamedTuple):
    """The protocol as one program (``run``) and as its stages, for a host loop that can
    stop between chunks and resume from a saved ``ProtocolCarry``:

        carry = init(key, eta, sigma)
        for i in range(num_chunks):
            carry, record_i = chunk(carry, key, i)
        result = finish(carry, key, records)     # records: the record_i stacked on axis 0

    gives what ``run(key, eta, sigma)`` gives (the same updates and random stream). The stages
    are pure and unjitted: vmap and jit them as ``run`` is (``chunk``'s index is shared).
    """

    run: Callable[..., ProtocolResult]  # (key, eta=None, sigma=None) -> ProtocolResult, one compiled program
    env: Any
    agent: Agent
    num_chunks: int  # chunks of eval_every updates, the last holding num_updates % eval_every if not 0
    init: Callable[..., ProtocolCarry]  # (key, eta=None, sigma=None) -> ProtocolCarry
    chunk: Callable[..., tuple[ProtocolCarry, ChunkRecord]]  # (carry, key, index) -> (carry, record)
    finish: Callable[..., ProtocolResult]  # (carry, key, records [num_chunks]) -> ProtocolResult


def make_protocol(
    config: Config,
    num_episodes: int = 10,
    progress_fn: Callable[[dict[str, Any]], None] | None = None,
    sampled_episodes: int = 0,
    test_settings: Sequence[TestSetting] = (),
    select_by: str = "evaluation",
) -> Protocol:
    """``Protocol.run(key, eta=None, sigma=None) -> ProtocolResult``, one jitted program.

    Training is ``make_trainer(config)``'s with its own evaluation off, run in chunks of
    ``eval_every`` updates (the same updates and random stream as ``make_train(config)(key,
    eta, sigma)``: evaluations draw from their own keys). After every chunk the parameters
    are evaluated as the trainer would (``num_eval_envs`` episodes, ``deterministic_eval``)
    and kept, with their normalizer, if they scored best so far; the best are then executed
    for ``num_episodes`` deterministic episodes under the training setting (and, with
    ``sampled_episodes`` > 0, for that many more with sampled actions, from their own key;
    as many as ``num_episodes`` run as one episode loop vmapped over the mode, a smaller
    program with the same episodes), and under each of ``test_settings`` (``tests``: one
    vmapped episode loop per mechanism, ``mcar``, ``burst`` and ``dead`` sharing one
    (``as_burst``); all from one key: common random numbers).

    ``select_by="training"`` scores each chunk by its training episodes instead, the mean
    over its updates of the ``episode_return`` metric (the last finished episodes' mean
    return, corrupted as training sees them), as Baselines-style model selection by training
    performance does: no evaluation episodes run during training at all, and
    ``eval_returns`` holds these scores. ``select_by="update"`` is the paper's rule ("save
    the trained model every 2048 timesteps", one update at its layout, and execute the one
    with the best training performance): after every update k the parameters θ_k that
    collected its rollout are kept if that update's ``episode_return`` is the best so far,
    so the kept model is the one the score measured rather than a chunk's last; a chunk's
    ``eval_returns`` entry is its best update's score.

    The evaluation is unconditional rather than a ``lax.cond`` inside the update: under
    ``vmap`` (seeds, settings) a cond on the batched update counter becomes a select that
    would run the evaluation after every update.
    """
    if config.eval_every <= 0:
        raise ConfigError(
            f"eval_every={config.eval_every}: the protocol keeps the best parameters by evaluation return; "
            "give eval_every > 0"
        )
    if not isinstance(num_episodes, int) or num_episodes <= 0:
        raise ConfigError(f"episodes={num_episodes!r}: must be a positive integer")
    if not isinstance(sampled_episodes, int) or isinstance(sampled_episodes, bool) or sampled_episodes < 0:
        raise ConfigError(f"sampled_episodes={sampled_episodes!r}: must be an integer >= 0 (0: none)")
    if select_by not in SELECT_BY:
        raise ConfigError(f"select_by={select_by!r} is unknown; allowed: {', '.join(SELECT_BY)}")
    for test in test_settings:
        check_test_setting(test)
    trainer = make_trainer(dataclasses.replace(config, eval_every=0), progress_fn)
    env, agent = trainer.env, trainer.agent
    every = config.eval_every
    num_full, rest = divmod(config.num_updates, every)
    num_chunks = num_full + (rest > 0)

    def eval_key(key, index):
        # Chunk i's evaluation key, whatever the loop that asks (num_full + 1 keys: the keys
        # of the versions that trained a last, shorter chunk as a program of its own).
        return jax.random.split(jax.random.fold_in(key, 2), num_full + 1)[index]

    def keeping_best(carry: tuple[TrainState, Snapshot], scheduled_update):
        # One update; θ_k, the parameters that collected its rollout, scored by its training return.
        state, best = carry
        acted = Snapshot(state.params, state.norm, None, state.update)
        state, metrics = trainer.step(state, scheduled_update)
        return (state, _keep_better(best, acted._replace(eval_return=metrics["episode_return"]))), metrics

    def train_chunk(carry: ProtocolCarry, key, index) -> tuple[ProtocolCarry, ChunkRecord]:
        # With a shorter last chunk every chunk runs eval_every update slots, of which the
        # last chunk fills `rest`: one compiled update (and evaluation) serves them all.
        num_active = jnp.minimum(every, config.num_updates - index * every) if rest else None
        active = jnp.arange(every) < (every if num_active is None else num_active)  # the slots that ran
        if select_by == "update":
            (state, best), metrics = scan_updates(keeping_best, (carry.state, carry.best), every, None, num_active)
            score = jnp.max(jnp.where(active, metrics["episode_return"], -jnp.inf))
            return ProtocolCarry(state, best), ChunkRecord(metrics, score, state.update)
        state, metrics = trainer.run(carry.state, every, None, num_active)
        if select_by == "training":  # the chunk's active updates' training returns
            score = jnp.sum(jnp.where(active, metrics["episode_return"], 0.0)) / jnp.sum(active)
        else:
            score = evaluate(
                env,
                agent,
                state.params,
                state.norm,
                state.setting,
                key,
                config.num_eval_envs,
                config.episode_length,
                config.deterministic_eval,
            )
        best = _keep_better(carry.best, Snapshot(state.params, state.norm, score, state.update))
        return ProtocolCarry(state, best), ChunkRecord(metrics, score, state.update)

    def init(key: jax.Array, eta=None, sigma=None) -> ProtocolCarry:
        state = trainer.init(key, eta, sigma)
        return ProtocolCarry(
            state, Snapshot(state.params, state.norm, jnp.asarray(-jnp.inf, jnp.float32), state.update)
        )

    def chunk(carry: ProtocolCarry, key: jax.Array, index) -> tuple[ProtocolCarry, ChunkRecord]:
        return train_chunk(carry, eval_key(key, index), index)

    def finish(carry: ProtocolCarry, key: jax.Array, records: ChunkRecord) -> ProtocolResult:
        # [chunks, eval_every] -> [num_updates]: the last chunk's unfilled slots dropped
        metrics = {k: v.reshape((num_chunks * every,))[: config.num_updates] for k, v in records.metrics.items()}
        scores, updates = records.eval_return, records.eval_update
        k_execute = jax.random.fold_in(key, 1)
        best = carry.best
        run_best = functools.partial(execute, env, agent, best.params, best.norm, carry.state.setting)
        k_sampled = jax.random.fold_in(key, 3)
        sampled = None
        if sampled_episodes == num_episodes:
            # Both executions as one episode loop vmapped over the mode (the mean action, then
            # sampled actions), each from its own key as below: the same episodes, and one
            # compiled copy of the env step, the agent and the belief's scoring instead of two
            # (a tiny Hopper BI sweep program compiled 46 s longer with the second copy).
            modes = jnp.asarray([True, False])
            both = jax.vmap(lambda k, mode: run_best(k, num_episodes, config.episode_length, deterministic=mode))(
                jnp.stack([k_execute, k_sampled]), modes
            )
            episodes, sampled = (jax.tree.map(lambda x, i=i: x[i], both) for i in (0, 1))
        else:
            episodes = run_best(k_execute, num_episodes, config.episode_length)
            if sampled_episodes:
                sampled = run_best(k_sampled, sampled_episodes, config.episode_length, deterministic=False)
        tests = execute_tests(best, carry.state.setting, jax.random.fold_in(key, 4))
        return ProtocolResult(carry.state, metrics, scores, updates, best, episodes, sampled, tests)

    def execute_tests(best: Snapshot, setting: Corruption, key) -> tuple[EpisodeMetrics, ...]:
        def run_group(mechanism, etas, sigmas, lengths):
            def one(eta, sigma, length):
                test = with_setting(setting, eta, sigma, mechanism, length)
                return execute(env, agent, best.params, best.norm, test, key, num_episodes, config.episode_length)

            return jax.vmap(one)(etas, sigmas, lengths)

        return tuple(run_grouped(test_settings, run_group, setting.eta, setting.sigma))

    def protocol_fn(key: jax.Array, eta: jax.Array, sigma: jax.Array) -> ProtocolResult:
        # jit_one_signature hands over the key as uint32[2] and η, σ as float32
        carry, records = jax.lax.scan(lambda c, i: chunk(c, key, i), init(key, eta, sigma), jnp.arange(num_chunks))
        return finish(carry, key, records)

    return Protocol(jit_one_signature(config, protocol_fn), env, agent, num_chunks, init, chunk, finish)


# ---- one episode, step by step; execution time ----------------------------------------------


class EpisodeTrace(NamedTuple):
    """One environment's episode [T, ...] in the task's own units (``alive`` marks its steps)."""

    clean: jax.Array  # s_t [T, D]
    obs: jax.Array  # x_t [T, D], zeros where missing
    mask: jax.Array  # w_t [T, D] bool
    belief_mean: jax.Array  # μ_t [T, D] (NaN for methods without a belief)
    belief_std: jax.Array  # √diag Σ_t [T, D] (NaN for methods without a belief)
    reward: jax.Array  # [T]
    alive: jax.Array  # [T] bool: the step belongs to the first episode
    inputs: Any  # the agent's StepInput [T, ...], normalized (for timing the agent alone)
    body_pos: jax.Array  # [T, bodies, 3] world positions after the step (the renderer's input)
    body_rot: jax.Array  # [T, bodies, 4] world orientations (quaternions) after the step
    qpos: jax.Array  # [T, nq] generalized positions after the step (MuJoCo's renderer's input)


def _record_episode(env, agent: Agent, params, norm, setting: Corruption, key, episode_length: int) -> EpisodeTrace:
    """Runs one deterministic episode in one environment and keeps every step."""
    k_reset, k_steps = jax.random.split(raw_key(key))
    carry = reset(env, agent, params, k_reset, 1, setting)
    has_belief = isinstance(carry.agent_state, Belief)

    def step(state, k):
        carry, alive = state
        carry, (transition, _) = env_step(env, agent, params, norm, setting, carry, k, deterministic=True)
        if has_belief:
            mean = normalization.denormalize(norm, carry.agent_state.mean)
            var = jnp.diagonal(carry.agent_state.cov, axis1=-2, axis2=-1)
            std = jnp.sqrt(jnp.maximum(var, 0.0)) * normalization.std(norm)
        else:
            mean = std = jnp.full_like(transition.raw_clean, jnp.nan)
        record = (transition.raw_clean, transition.raw_obs, transition.inp.mask, mean, std)
        record += (transition.env_reward, alive, transition.inp)
        record += envs.poses(carry.env_state)
        alive = alive & ~(transition.termination + transition.truncation > 0)
        return (carry, alive), jax.tree.map(lambda x: x[0], record)

    _, record = jax.lax.scan(step, (carry, jnp.ones((1,), bool)), jax.random.split(k_steps, episode_length))
    return EpisodeTrace(*record)


def _median_seconds(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _episode_reward(env, agent, params, norm, setting, key, episode_length):
    return run_episodes(env, agent, params, norm, setting, raw_key(key), 1, episode_length, True).reward


def _agent_alone(agent, params, inputs, noise_var):
    return agent.unroll(params, agent.initial_state(params), inputs, noise_var)[1].loc


# Jitted once per (env, agent, length): settings and parameters are arguments, not constants,
# so timing an episode and then plotting the same one compile its program once.
record_episode = jax.jit(_record_episode, static_argnums=(0, 1, 6))
record_episode.__doc__ = """``record_episode(env, agent, params, norm, setting, key, episode_length) -> EpisodeTrace``:
one deterministic episode in one environment, every step kept (jitted; env, agent and
length static)."""
_episode_program = jax.jit(_episode_reward, static_argnums=(0, 1, 6))
_agent_program = jax.jit(_agent_alone, static_argnums=0)


def time_execution(
    env,
    agent: Agent,
    params,
    norm,
    setting: Corruption,
    key,
    episode_length: int,
    repeats: int = 3,
    turn: Callable[[], Any] = contextlib.nullcontext,
) -> dict[str, float]:
    """Seconds per episode for one environment, after compilation (median of ``repeats``):

    * ``episode_s``: agent and environment, one full-length episode (``episode_length`` steps);
    * ``model_s``: the agent alone (imputer, policy, value) over that episode's recorded
      inputs: the paper's model run time, which for BI-PPO is the belief filter's cost.

    ``turn()`` wraps the timed calls only (e.g. a lock on a device shared between processes).
    """
    args = (env, agent, params, norm, setting, key, episode_length)
    inputs = record_episode(*args).inputs
    noise_var = noise_variance(norm, setting.sigma)
    episode = _episode_program.lower(*args).compile()
    model = _agent_program.lower(agent, params, inputs, noise_var).compile()
    with turn():
        jax.block_until_ready(episode(*args[2:6]))
        episode_s = _median_seconds(lambda: episode(*args[2:6]), repeats)
        jax.block_until_ready(model(params, inputs, noise_var))
        model_s = _median_seconds(lambda: model(params, inputs, noise_var), repeats)
    return {"episode_s": episode_s, "model_s": model_s}


# ---- a saved run folder ---------------------------------------------------------------------


def summarize(episodes: EpisodeMetrics) -> dict[str, float]:
    """Means (and std of the reward and MSE) over episodes [N] of one setting."""
    e = jax.tree.map(np.asarray, episodes)
    return {
        "reward_mean": float(np.mean(e.reward)),
        "reward_std": float(np.std(e.reward)),
        "length_mean": float(np.mean(e.length)),
        "imputation_mse_mean": float(np.mean(e.imputation_mse)),
        "imputation_mse_std": float(np.std(e.imputation_mse)),
        "belief_nll": float(np.mean(e.belief_nll)),
        "belief_nll_median": float(np.mean(e.belief_nll_median)),  # mean over episodes of each one's median
        "belief_coverage": float(np.mean(e.belief_coverage)),
        "belief_nll_invalid": float(np.mean(e.belief_nll_invalid)),
    }


def evaluate_run(
    run_dir: str,
    which: str = "best",
    etas: Sequence[float] | None = None,
    sigmas: Sequence[float] | None = None,
    num_episodes: int = 10,
    seed: int = 0,
    seed_index: int = 0,
    timing: bool = True,
    actions: str = "mean",
    mechanisms: Sequence[str] | None = None,
    burst_lengths: Sequence[float] | None = None,
) -> list[dict[str, Any]]:
    """Executes a saved run's policy under every test setting (``settings_grid``: mechanisms ×
    η × σ, × L for ``burst``; default: the run's own).

    The settings run in one compiled program per mechanism (``mcar``, ``burst`` and ``dead``
    share one: ``as_burst``), all with the same key (common random numbers: the same initial
    states; the masks and noise differ only through the setting). ``actions``: ``mean`` (the
    policy mean, the protocol's default) or ``sampled`` (as in training; see ``execute``).
    Returns one row per setting: the ``summarize`` fields, and ``episode_s``/``model_s`` if
    ``timing`` (always timed with the mean action).
    """
    if actions not in ACTIONS:
        raise ConfigError(f"actions={actions!r}: allowed: {', '.join(ACTIONS)}")
    from bippo_jax.inference import load_run

    run = load_run(run_dir, which, seed_index)
    config = run.config
    grid = settings_grid(config, etas, sigmas, mechanisms, burst_lengths)
    env = envs.env_from_config(config)
    key = jax.random.PRNGKey(seed)
    deterministic = actions == "mean"

    def run_group(mechanism, etas, sigmas, lengths):
        def one(eta, sigma, length):
            setting = with_setting(run.setting, eta, sigma, mechanism, length)
            return execute(
                env, run.agent, run.params, run.norm, setting, key, num_episodes, config.episode_length, deterministic
            )

        return jax.jit(jax.vmap(one))(etas, sigmas, lengths)

    episodes_of = dict(zip(grid, run_grouped(grid, run_group), strict=True))
    rows = []
    for g in grid:
        row = {"env": config.env, "method": config.method, "mechanism": g.mechanism}
        row.update(train_mechanism=config.mechanism, train_eta=config.eta, train_sigma=config.sigma)
        if config.mechanism == "burst":
            row["train_burst_length"] = config.burst_length
        row.update(eta=g.eta, sigma=g.sigma, burst_length=g.burst_length, episodes=num_episodes)
        row["actions"] = actions
        row["checkpoint_update"] = run.checkpoint.update
        row.update(summarize(episodes_of[g]))
        if timing:
            setting = with_setting(run.setting, g.eta, g.sigma, g.mechanism, g.burst_length)
            row.update(time_execution(env, run.agent, run.params, run.norm, setting, key, config.episode_length))
        rows.append(row)
    return rows


def render_run(run_dir: str, path: str, which: str, seed: int, seed_index: int, setting_row: dict) -> list[str]:
    """One deterministic episode of a saved run under ``setting_row``'s test setting (an
    ``evaluate_run`` row), from ``record_episode`` (``bippo_jax.render``): a self-contained
    page at ``path`` (.html: the episode drawn by MuJoCo's renderer beside the belief plot),
    the plot beside it (.png) and Brax's interactive viewer (``_viewer.html``, which loads its
    scripts from the network). Without an OpenGL backend the page says why in the
    animation's place. Returns the paths written."""
    from bippo_jax import render, run_io
    from bippo_jax.inference import load_run

    run = load_run(run_dir, which, seed_index)
    config = run.config
    g = setting_row
    setting = with_setting(run.setting, g["eta"], g["sigma"], g["mechanism"], g["burst_length"])
    env = envs.env_from_config(config)
    trace = record_episode(
        env, run.agent, run.params, run.norm, setting, jax.random.PRNGKey(seed), config.episode_length
    )
    length = "" if g["burst_length"] is None else f" L={g['burst_length']:g}"
    title = f"{config.env} {config.method}, tested under {g['mechanism']}{length} η={g['eta']:g} σ={g['sigma']:g}"
    stem = path[: -len(".html")]
    plot, viewer = stem + ".png", stem + "_viewer.html"
    plot_png = render.belief_figure(trace, plot, title)
    try:
        animation, note = render.episode_animation(envs.mj_model(env), trace, env.dt), ""
    except render.RenderUnavailable as err:
        animation, note = None, f"The episode could not be drawn here: {err}"
        print(f"warning: {note}")
    run_io.write_atomic(path, render.episode_page(title, animation, plot_png, note))
    if envs.is_playground(config.env):  # Brax's viewer draws Brax systems only
        return [path, plot]
    run_io.write_atomic(viewer, render.episode_html(env, trace))
    return [path, plot, viewer]


USAGE = """usage: python -m bippo_jax.evaluate RUN_DIR [key=value ...]

Executes a trained run's policy (the mean action, or sampled) for `episodes` episodes
under each test setting mechanism x eta x sigma (x burst_length for burst), and prints
and writes (RUN_DIR/eval.json, or out=) the episode reward (mean and std), the
imputation MSE, the belief's calibration (BI-PPO: NLL per dimension and the fraction of
true components inside +-2 std) and the execution time per episode.
keys:
  which=best        checkpoint: best (by evaluation return), latest, or an update number
  eta=0,0.3,0.6     test missing ratios (default: the training one)
  sigma=0.1,1       test noise factors (default: the training one)
  mechanism=burst,dead  test missing mechanisms: mcar, mar, burst, dead (default: the
                    training one; one compile per mechanism)
  burst_length=1,5,20   burst's L, the mean steps between redraws of a sensor's state
                    (default: the training one, if it trained under burst)
  episodes=10       episodes per setting
  seed=0            the evaluation's PRNG seed
  seed_index=0      which seed of a multi-seed run
  actions=mean      mean (the deterministic policy, the protocol's default) or sampled (as in
                    training: the states the transition model was trained on)
  timing=true       also measure seconds per episode (one env; agent+env and agent alone;
                    always with the mean action)
  out=FILE          where to write the JSON (default RUN_DIR/eval.json)
  render=FILE.html  also draw one episode (the first test setting, seed's key): FILE.html,
                    one self-contained page with the episode drawn by MuJoCo's renderer
                    beside the belief plot (true state, observations, missing steps,
                    belief mean +-2 std), the plot alone in FILE.png, and Brax's 3-D viewer
                    in FILE_viewer.html (its scripts load from the web)
"""

_KEYS = ("which", "eta", "sigma", "mechanism", "burst_length", "episodes", "seed", "seed_index", "actions", "timing")
_KEYS += ("out", "render")
ACTIONS = ("mean", "sampled")


def _floats(key: str, text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"{key}={text!r}: expected comma-separated numbers, e.g. {key}=0,0.3") from None


def _count(key: str, text: str, minimum: int) -> int:
    if not text.isdigit() or int(text) < minimum:
        raise ConfigError(f"{key}={text!r}: expected an integer >= {minimum}")
    return int(text)


def parse_args(argv: Sequence[str]) -> tuple[str, dict[str, Any]]:
    """(run_dir, evaluate_run keyword arguments + 'out'); ConfigError on bad input."""
    if not argv or "=" in argv[0]:
        raise ConfigError("give the run folder first: python -m bippo_jax.evaluate RUN_DIR [key=value ...]")
    run_dir, overrides = argv[0], parse_overrides(list(argv[1:]))
    unknown = sorted(set(overrides) - set(_KEYS))
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(unknown)}; allowed: {', '.join(_KEYS)}")
    if not os.path.isdir(run_dir):
        raise ConfigError(f"run folder {run_dir!r} does not exist")
    kwargs: dict[str, Any] = {"which": overrides.get("which", "best"), "out": overrides.get("out")}
    if "eta" in overrides:
        kwargs["etas"] = _floats("eta", overrides["eta"])
    if "sigma" in overrides:
        kwargs["sigmas"] = _floats("sigma", overrides["sigma"])
    check_corruption(kwargs.get("etas", []), kwargs.get("sigmas", []))
    if "mechanism" in overrides:  # checked with the rest of the grid by settings_grid, before compiling
        kwargs["mechanisms"] = [m.strip() for m in overrides["mechanism"].split(",") if m.strip()]
    if "burst_length" in overrides:
        kwargs["burst_lengths"] = _floats("burst_length", overrides["burst_length"])
    kwargs["num_episodes"] = _count("episodes", overrides.get("episodes", "10"), 1)
    kwargs["seed"] = _count("seed", overrides.get("seed", "0"), 0)
    kwargs["seed_index"] = _count("seed_index", overrides.get("seed_index", "0"), 0)
    timing = overrides.get("timing", "true").lower()
    if timing not in ("true", "false", "1", "0"):
        raise ConfigError(f"timing={timing!r}: expected true or false")
    kwargs["timing"] = timing in ("true", "1")
    kwargs["actions"] = overrides.get("actions", "mean")  # checked by evaluate_run, before it loads anything
    kwargs["render"] = overrides.get("render")
    if kwargs["render"] is not None:
        if not kwargs["render"].endswith(".html"):
            raise ConfigError(
                f"render={kwargs['render']!r}: give a file name ending in .html (the plot goes beside it)"
            )
        folder = os.path.dirname(os.path.abspath(kwargs["render"]))
        if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
            raise ConfigError(f"render={kwargs['render']!r}: the folder {folder!r} does not exist or is not writable")
    return run_dir, kwargs


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    header = (
        "| mechanism | L | eta | sigma | reward | imputation MSE | belief NLL (mean) | belief NLL (median) "
        "| inside ±2σ | steps without a density | episode s | model s |"
    )
    lines = [header, "|" + "---|" * 12]
    for r in rows:
        timing = [f"{r[k]:.3f}" if k in r else "" for k in ("episode_s", "model_s")]
        lines.append(
            f"| {r['mechanism']} | {'' if r['burst_length'] is None else format(r['burst_length'], 'g')} "
            f"| {r['eta']:g} | {r['sigma']:g} | {r['reward_mean']:.1f} ± {r['reward_std']:.1f} "
            f"| {r['imputation_mse_mean']:.4f} | {r['belief_nll']:.3f} | {r['belief_nll_median']:.3f} "
            f"| {r['belief_coverage']:.3f} | {r['belief_nll_invalid']:.4f} | " + " | ".join(timing) + " |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("help", "-h", "--help") for a in argv):
        print(USAGE)
        return 0
    from bippo_jax import checkpoint, run_io

    try:
        run_dir, kwargs = parse_args(argv)
        out = kwargs.pop("out") or os.path.join(run_dir, "eval.json")
        render = kwargs.pop("render")
        checkpoint.find(run_dir, kwargs["which"])  # a missing checkpoint fails here, before compiling
        rows = evaluate_run(run_dir, **kwargs)
        if render:
            written = render_run(run_dir, render, kwargs["which"], kwargs["seed"], kwargs["seed_index"], rows[0])
            print("wrote " + ", ".join(written))
        run_io.write_atomic(
            out,
            json.dumps(
                {"run_dir": run_dir, "device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": rows},
                indent=2,
            ),
        )
    except (ConfigError, checkpoint.CheckpointError, OSError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(rows))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
