"""One training update in phases: ``TrainState -> (TrainState, metrics)``.

    collect      the rollout, and the agent's step on the pending observation
    make_batch   rewards to learn from, GAE, the normalizer's units, the update's sequences
    learn        ``joint_update`` (J on all parameters, one Adam state) or, with
                 ``model_epochs`` > 0, ``two_phase_update`` (the actor-critic on the
                 rollout's policy inputs, then the model alone, each with its own Adam state)
    finish       the normalizer absorbs the rollout, evaluation, metrics, the next state

``Setup`` holds what every phase reads and the trainer fixes once when it is built
(``make_setup``); the variant of ``learn`` is chosen there too, not by branches inside the
traced step. Each phase is a top-level function of the setup, testable on its own.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from bippo_jax import kfac, normalization
from bippo_jax.agent import Agent, AgentOutput
from bippo_jax.config import Config
from bippo_jax.objective import (
    Batch,
    act_on_stored,
    actor_critic_loss,
    config_gae,
    gradients,
    minibatch_loss,
    model_loss,
    normalize_rewards,
    to_sequences,
    update_inputs,
    with_next_step,
)
from bippo_jax.rollout import (
    Corruption,
    EnvCarry,
    Transition,
    act,
    agent_input,
    bootstrap_value,
    evaluate,
    noise_variance,
    normalized_observations,
    rollout,
)

LOSS_METRICS = ("policy_objective", "value_loss", "model_nll", "entropy", "approx_kl", "clip_fraction")
METRIC_NAMES = (
    ("env_steps", "episode_return", "episodes")
    + LOSS_METRICS
    + ("imputation_mse", "missing_fraction", "grad_norm", "skipped_steps", "belief_fallbacks")
)
# skipped_steps: the fraction of the update's gradient steps whose gradient was not finite and
# that therefore left the parameters and the optimizer state as they were (``finite_step``).
# belief_fallbacks: the fraction of the rollout's steps whose new imputer state came out
# non-finite and was replaced by a finite one (BI-PPO: ``belief.finite_or``).
# Health flags (1.0 = every entry finite), checked on the host between chunks to name where a
# NaN/Inf first appeared: the networks' parameters after the update, and the imputer state
# (BI-PPO's beliefs) carried out of the rollout.
HEALTH_METRICS = ("params_finite", "imputer_state_finite")
EVAL_METRIC = "eval_return"  # present when config.eval_every > 0
# The order in which one update computes its metrics (rollout, losses, new parameters,
# evaluation): of several NaN/Inf in the same update, the first in this order came first.
FAILURE_ORDER = (
    ("imputer_state_finite", "imputation_mse", "episode_return")
    + LOSS_METRICS
    + ("grad_norm", "params_finite", EVAL_METRIC)
)


def metric_names(config: Config) -> tuple[str, ...]:
    return METRIC_NAMES + HEALTH_METRICS + ((EVAL_METRIC,) if config.eval_every > 0 else ())


def all_finite(tree) -> jax.Array:
    """[] float32: 1.0 if every entry of every floating leaf of ``tree`` is finite, else 0.0."""
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)).astype(jnp.float32) if flags else jnp.ones((), jnp.float32)


def finite_step(grads, stepped: tuple, unchanged: tuple) -> tuple[tuple, jax.Array]:
    """``stepped`` (the parameters and optimizer state after the step) where every entry of
    ``grads`` is finite, else ``unchanged`` (those before it), and 1.0 where the step was
    skipped. optax.apply_if_finite's rule without its counters, so a state keeps the
    structure saved by runs made before the rule: one NaN/Inf gradient (a belief's likelihood
    overflowing, say) would otherwise turn every parameter NaN through the clipping's 0 · ∞,
    and a run of a vmapped grid with NaN actions slows every run of it (MJX's solver then
    runs to its iteration cap)."""
    finite = all_finite(grads) > 0
    kept = jax.tree.map(lambda new, old: jnp.where(finite, new, old), stepped, unchanged)
    return kept, 1.0 - finite.astype(jnp.float32)


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    norm: normalization.NormStats
    env: EnvCarry
    setting: Corruption
    key: jax.Array
    update: jax.Array  # [] int32, updates done
    last_return: jax.Array  # [] mean return of the latest update in which episodes finished
    eval_return: jax.Array  # [] mean return of the latest evaluation (0 before the first)
    reward_stats: normalization.NormStats  # running variance of the discounted return [1]
    discounted_return: jax.Array  # [B] running discounted return per env (for reward_stats)


class Setup(NamedTuple):
    """What every phase reads, fixed when the trainer is built (``make_setup``)."""

    config: Config
    env: Any
    agent: Agent
    optimizer: optax.GradientTransformation  # the joint update's, or the actor-critic's
    model_optimizer: optax.GradientTransformation  # the model phase's (model_epochs > 0)
    split_envs: Callable[..., Any]  # the env axis over devices (identity on one)
    has_model: bool  # the imputer has parameters (BI's, EI's model; not FA's, PPO's)
    kfac: Any = None  # optimizer=kfac: kfac-jax's preconditioner (bippo_jax.kfac)

    @property
    def num_chunks(self) -> int:
        return self.config.unroll_length // self.config.seq_len

    @property
    def two_phase(self) -> bool:
        return self.config.model_epochs > 0

    @property
    def refilter_per_epoch(self) -> bool:
        # An LSTM trains through its state, so its sequences are always unrolled whole.
        return self.config.refilter == "epoch" and not self.agent.imputer.trains_through_state

    @property
    def reads_rollout_states(self) -> bool:  # refilter=rollout: the states the rollout carried
        return self.config.refilter == "rollout" and not self.agent.imputer.trains_through_state


def make_setup(config: Config, env, agent: Agent, split_envs: Callable[..., Any]) -> Setup:
    # One Adam state for all parameters (the joint update), or one per phase (model_epochs > 0),
    # each annealed over its own gradient steps per update.
    optimizer = make_optimizer(config, config.update_epochs * config.num_minibatches)
    model_optimizer = (
        make_optimizer(config, config.model_epochs * config.num_minibatches) if config.model_epochs else optimizer
    )
    has_model = bool(jax.tree.leaves(jax.eval_shape(agent.init, jax.random.PRNGKey(0))["imputer"]))
    preconditioner = kfac.make_preconditioner(agent, config) if config.optimizer == "kfac" else None
    return Setup(config, env, agent, optimizer, model_optimizer, split_envs, has_model, preconditioner)


def make_optimizer(config: Config, steps_per_update: int) -> optax.GradientTransformation:
    """Adam at ``config.lr_schedule``'s step size; gradient clipping (``max_grad_norm``)
    happens per term of J in ``gradients``.

    ``linear``: α = learning_rate · (1 − u / num_updates) in update u = ⌊n / steps_per_update⌋,
    n the gradient steps this Adam state has taken (Baselines' ppo2 anneal, held constant
    within an update). ``constant`` keeps a float step size, so its optimizer state is the
    one saved by runs made before the schedule existed.
    """
    return optax.adam(step_size_schedule(config, steps_per_update), eps=config.adam_eps)


def step_size_schedule(config: Config, steps_per_update: int) -> float | optax.Schedule:
    """Adam's step size: the float ``learning_rate`` (``constant``), or for ``linear`` the
    schedule n ↦ learning_rate · (1 − ⌊n / steps_per_update⌋ / num_updates) of the gradient
    steps n taken so far."""
    if config.lr_schedule == "constant":
        return config.learning_rate

    def step_size(count):
        update = (count // steps_per_update).astype(jnp.float32)
        return config.learning_rate * (1.0 - update / config.num_updates)

    return step_size


def init_opt_state(setup: Setup, params, state: TrainState | None = None, key: jax.Array | None = None):
    """The optimizer state for ``params``. K-FAC's factors are shaped by the update's batch,
    which ``state`` (every field but its optimizer state) gives."""
    if setup.config.optimizer == "kfac":
        batch_shapes = jax.eval_shape(lambda s: make_batch(setup, s, collect(setup, s, key, key), key).batch, state)
        batch = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), batch_shapes)
        return kfac.init_state(setup.kfac, params, batch, key)
    if setup.two_phase:
        return {
            "actor_critic": setup.optimizer.init(params["actor_critic"]),
            "imputer": setup.model_optimizer.init(params["imputer"]),
        }
    return setup.optimizer.init(params)


# --- collect ------------------------------------------------------------------------------


class Collected(NamedTuple):
    """One rollout, as the update receives it."""

    env: EnvCarry  # the envs and carried agent states after it
    transitions: Transition  # [C, L, B, ...]
    start_states: Any  # [C, B, ...] the agent state entering each stored sequence
    episodes: Any  # the episodes that ended in it (count, return sum)
    pending: AgentOutput  # the agent's step on the pending observation (its V bootstraps GAE)


def collect(setup: Setup, state: TrainState, k_rollout: jax.Array, k_bootstrap: jax.Array) -> Collected:
    """num_envs × unroll_length steps of the current policy (``rollout.rollout``), split over
    the devices, and the agent's step on the observation pending after them."""
    config = setup.config
    env_carry, transitions, start_states, episodes = rollout(
        setup.env,
        setup.agent,
        state.params,
        state.norm,
        state.setting,
        state.env,
        k_rollout,
        setup.num_chunks,
        config.seq_len,
        keep_policy_input=setup.two_phase,
        keep_state_before=setup.reads_rollout_states,
    )
    split = setup.split_envs
    env_carry, transitions, start_states = split(env_carry), split(transitions, axis=2), split(start_states, axis=1)
    # with model_epochs the pending step's policy input also follows the last chunk (minibatch GAE)
    _, _, pending = act(setup.agent, state.params, state.norm, state.setting, env_carry, k_bootstrap)
    return Collected(env_carry, transitions, start_states, episodes, pending)


# --- make_batch ---------------------------------------------------------------------------


class Prepared(NamedTuple):
    """What the update learns from: the sequences and what recomputing advantages needs."""

    batch: Batch
    norm: normalization.NormStats  # the statistics the update sees
    noise_var: jax.Array  # the corruption's noise variance in those units
    env: EnvCarry  # the rollout's envs, carried states in those units
    transitions: Transition  # [C, L, B, ...] in those units
    rewards: jax.Array  # [T, B] scaled, maybe normalized
    reward_stats: normalization.NormStats
    discounted_return: jax.Array
    setting: Corruption
    k_bootstrap: jax.Array  # the key of the pending step, for a recomputed bootstrap V


def flat_time(setup: Setup, x: jax.Array) -> jax.Array:
    """[C, L, B, ...] -> [T, B, ...]"""
    return x.reshape((setup.config.unroll_length,) + x.shape[2:])


def chunked(setup: Setup, x: jax.Array) -> jax.Array:
    """[T, B] -> [C, L, B]"""
    return x.reshape((setup.num_chunks, setup.config.seq_len) + x.shape[1:])


def from_sequences(setup: Setup, x: jax.Array) -> jax.Array:
    """[C·B, L] -> [T, B], the inverse of to_sequences(chunked(.))."""
    x = x.reshape((setup.num_chunks, -1, setup.config.seq_len))
    return jnp.swapaxes(x, 1, 2).reshape((setup.config.unroll_length, -1))


def advantages_and_targets(setup: Setup, rewards, transitions: Transition, values, bootstrap):
    """GAE over the rollout: rewards, values [T, B], bootstrap [B] -> (Â, V targets) [T, B]."""
    terminations, truncations = flat_time(setup, transitions.termination), flat_time(setup, transitions.truncation)
    return config_gae(setup.config, rewards, values, bootstrap, terminations, truncations)


def update_normalizer(setup: Setup, norm, transitions: Transition):
    if not setup.config.normalize_observations:
        return norm
    if setup.agent.imputer.observes_clean:
        return normalization.update_stats(norm, transitions.raw_clean, jnp.ones_like(transitions.inp.mask))
    return normalization.update_stats(norm, transitions.raw_obs, transitions.inp.mask)


def renormalize_states(setup: Setup, states, old, new):
    """[B, ...] carried imputer states into the ``new`` statistics' units."""
    if not jax.tree.leaves(states):  # stateless methods carry ()
        return states
    return jax.vmap(setup.agent.imputer.renormalize, in_axes=(0, None, None))(states, old, new)


def in_new_units(setup: Setup, collected: Collected, old, new) -> Collected:
    """``normalize_before_update``: the rollout's inputs normalized with the ``new``
    statistics instead of ``old`` (missing slots stay 0), and the stored sequence starts
    [C, B, ...] and the states carried out of the rollout [B, ...] mapped into its units."""
    t = collected.transitions
    obs, clean_obs = normalized_observations(new, t.raw_obs, t.inp.mask, t.raw_clean)
    start_states = collected.start_states
    if jax.tree.leaves(start_states):
        start_states = jax.vmap(renormalize_states, in_axes=(None, 0, None, None))(setup, start_states, old, new)
    env_carry = collected.env._replace(agent_state=renormalize_states(setup, collected.env.agent_state, old, new))
    transitions = t._replace(inp=t.inp._replace(obs=obs, clean_obs=clean_obs))
    return collected._replace(env=env_carry, transitions=transitions, start_states=start_states)


def following(setup: Setup, stored, pending):
    """What comes after each sequence, stored [C, L, B, ...], pending [B, ...] -> [C·B, ...]:
    the next sequence's first step, or after the last chunk the pending one (the input
    bootstrap_value acts on, or its state)."""
    num_sequences = setup.config.num_sequences
    return jax.tree.map(
        lambda x, p: jnp.concatenate([x[1:, 0], p[None]]).reshape((num_sequences,) + p.shape[1:]),
        stored,
        pending,
    )


def make_batch(setup: Setup, state: TrainState, collected: Collected, k_bootstrap: jax.Array) -> Prepared:
    """Rewards to learn from, GAE on the rollout's V, and the update's sequences [N, L, ...]
    with what its variant reads (the step after each sequence, re-filtered policy inputs, the
    rollout's own states)."""
    config = setup.config
    t = collected.transitions
    rewards = flat_time(setup, t.env_reward) * config.reward_scaling
    reward_stats, discounted_return = state.reward_stats, state.discounted_return
    if config.normalize_rewards:
        dones = flat_time(setup, t.termination + t.truncation) > 0
        rewards, reward_stats, discounted_return = normalize_rewards(
            rewards, dones, reward_stats, discounted_return, config.gamma
        )
    advantages, targets = advantages_and_targets(setup, rewards, t, flat_time(setup, t.value), collected.pending.value)
    # The statistics the update sees: the rollout's, or (normalize_before_update, as Brax)
    # the ones that include it, with the batch and every carried state in their units.
    norm = state.norm
    if config.normalize_before_update:
        norm = update_normalizer(setup, state.norm, t)
        collected = in_new_units(setup, collected, state.norm, norm)
    noise_var = noise_variance(norm, state.setting.sigma)
    t = collected.transitions
    batch = Batch(
        transitions=jax.tree.map(to_sequences, t),
        start_state=jax.tree.map(lambda x: x.reshape((config.num_sequences,) + x.shape[2:]), collected.start_states),
        advantages=to_sequences(chunked(setup, advantages)),
        targets=to_sequences(chunked(setup, targets)),
    )
    if config.recompute_advantages == "minibatch":
        batch = with_minibatch_gae_inputs(setup, collected, batch, chunked(setup, rewards), norm, k_bootstrap)
    if setup.two_phase and config.normalize_before_update:
        batch = policy_inputs_in_update_units(setup, state.params, batch, noise_var)
    if setup.reads_rollout_states:
        batch = with_rollout_states(setup, collected, batch)
    assert batch.advantages.shape == (config.num_sequences, config.seq_len), batch.advantages.shape
    return Prepared(
        batch, norm, noise_var, collected.env, t, rewards, reward_stats, discounted_return, state.setting, k_bootstrap
    )


def with_minibatch_gae_inputs(setup: Setup, collected: Collected, batch: Batch, rewards, norm, k_bootstrap) -> Batch:
    """``recompute_advantages=minibatch``: the rewards [C, L, B] as sequences, and what each
    sequence's forward pass runs one step further on for its bootstrap V."""
    batch = batch._replace(rewards=to_sequences(rewards))
    if setup.two_phase and not setup.config.normalize_before_update:
        # The actor-critic phase acts on stored policy inputs: the pending one is the
        # imputer's output on the pending observation, as the next rollout step would
        # store it (the model is the rollout's until the model phase; the normalizer too).
        pending = (collected.pending.imputation.state, collected.pending.imputation.extra)
        return batch._replace(next_policy_input=following(setup, collected.transitions.policy_input, pending))
    pending = agent_input(collected.env, norm, k_bootstrap)
    return batch._replace(next_inp=following(setup, collected.transitions.inp, pending))


def policy_inputs_in_update_units(setup: Setup, rollout_params, batch: Batch, noise_var) -> Batch:
    """``model_epochs`` > 0 with ``normalize_before_update``: the rollout stored its policy
    inputs in the old units, so they are re-filtered once, forward only, in the update's,
    from the mapped starts under the rollout's model: the beliefs the joint update's first
    step re-filters. With ``recompute_advantages=minibatch`` one step past each sequence
    too, as the joint bootstrap step re-filters it (from this sequence's end, not from the
    next one's mapped start), which becomes next_policy_input."""
    _, out = jax.vmap(setup.agent.replay, in_axes=(None, 0, 0, None))(
        jax.lax.stop_gradient(rollout_params), batch.start_state, update_inputs(batch), noise_var
    )
    policy_input = (out.imputation.state, out.imputation.extra)
    steps = jax.tree.map(lambda x: x[:, : setup.config.seq_len], policy_input)
    batch = batch._replace(transitions=batch.transitions._replace(policy_input=steps))
    if batch.next_inp is None:
        return batch
    after = jax.tree.map(lambda x: x[:, setup.config.seq_len], policy_input)
    return batch._replace(next_inp=None, next_policy_input=after)


def with_rollout_states(setup: Setup, collected: Collected, batch: Batch) -> Batch:
    """``refilter=rollout``: the states the rollout carried into each step, what re-filtering
    with the rollout's parameters would give (validate keeps their units,
    normalize_before_update=false), and, for minibatch GAE, the state entering the step
    after each sequence."""
    step_states = batch.transitions.state_before
    if batch.next_inp is not None:
        after = following(setup, collected.transitions.state_before, collected.env.agent_state)
        step_states = with_next_step(step_states, after)
    return batch._replace(step_states=step_states, transitions=batch.transitions._replace(state_before=None))


# --- learn --------------------------------------------------------------------------------


def with_fresh_advantages(setup: Setup, prepared: Prepared, params, batch: Batch, out: AgentOutput) -> Batch:
    """Â and V targets from V under the current parameters (``recompute_advantages=epoch``):
    ``out`` is the agent re-run over the whole batch (for BI re-filtered, or on the stored
    policy inputs in the actor-critic phase), the bootstrap V recomputed too, then GAE as
    after the rollout."""
    fresh_bootstrap = bootstrap_value(
        setup.agent, params, prepared.norm, prepared.setting, prepared.env, prepared.k_bootstrap
    )
    values = jax.lax.stop_gradient(from_sequences(setup, out.value))
    adv, tgt = advantages_and_targets(
        setup, prepared.rewards, prepared.transitions, values, jax.lax.stop_gradient(fresh_bootstrap)
    )
    return batch._replace(advantages=to_sequences(chunked(setup, adv)), targets=to_sequences(chunked(setup, tgt)))


def refiltered(setup: Setup, params, batch: Batch, noise_var) -> Batch:
    """The state entering every step, from each sequence's stored start, under the epoch's
    starting parameters (forward only): ``refilter=epoch``."""
    _, states = jax.vmap(setup.agent.states_before, in_axes=(None, 0, 0, None))(
        jax.lax.stop_gradient(params), batch.start_state, update_inputs(batch), noise_var
    )
    return batch._replace(step_states=states)


def sgd_step_on(setup: Setup, part: str | None, part_loss):
    """A gradient step of ``params[part]`` (None: all parameters) on ``part_loss(params,
    minibatch, noise_var, key)``, with that part's Adam state (``model_epochs`` > 0 keeps
    one per part; the joint update one for all)."""
    part_optimizer = setup.model_optimizer if part == "imputer" else setup.optimizer
    own = lambda tree: tree if part is None else tree[part]  # noqa: E731
    with_own = lambda tree, value: value if part is None else tree | {part: value}  # noqa: E731

    def step(carry, inputs):
        minibatch, key = inputs
        params, opt_state, noise_var = carry
        grads, metrics, metrics["grad_norm"] = gradients(
            lambda p, *args: part_loss(with_own(params, p), *args),
            setup.config.max_grad_norm,
            own(params),
            minibatch,
            noise_var,
            key,
        )
        updates, own_state = part_optimizer.update(grads, own(opt_state), own(params))
        stepped = (optax.apply_updates(own(params), updates), own_state)
        (own_params, own_state), metrics["skipped_steps"] = finite_step(grads, stepped, (own(params), own(opt_state)))
        return (with_own(params, own_params), with_own(opt_state, own_state), noise_var), metrics

    return step


def epoch(setup: Setup, step, carry, key: jax.Array, batch: Batch):
    """One pass of ``step`` over the batch in num_minibatches shuffled minibatches of sequences."""
    config = setup.config
    minibatch_size = config.num_sequences // config.num_minibatches
    k_permutation, k_minibatches = jax.random.split(key)
    permutation = jax.random.permutation(k_permutation, config.num_sequences)
    shuffled = jax.tree.map(
        lambda x: x[permutation].reshape((config.num_minibatches, minibatch_size) + x.shape[1:]), batch
    )
    return jax.lax.scan(step, carry, (shuffled, jax.random.split(k_minibatches, config.num_minibatches)))


def joint_update(setup: Setup, prepared: Prepared, params, opt_state, k_epochs: jax.Array):
    """update_epochs epochs of J on all parameters, one Adam state: (params, opt_state,
    metrics averaged over the gradient steps)."""
    config, agent = setup.config, setup.agent
    step = sgd_step_on(setup, None, lambda *args: minibatch_loss(agent, config, *args))

    def run_epoch(carry, key):  # carry = (params, opt_state, noise_var)
        epoch_batch = prepared.batch
        if config.recompute_advantages == "epoch":
            _, out = jax.vmap(agent.replay, in_axes=(None, 0, 0, None))(
                carry[0], epoch_batch.start_state, epoch_batch.transitions.inp, prepared.noise_var
            )
            epoch_batch = with_fresh_advantages(setup, prepared, carry[0], epoch_batch, out)
        if setup.refilter_per_epoch:
            epoch_batch = refiltered(setup, carry[0], epoch_batch, prepared.noise_var)
        return epoch(setup, step, carry, key, epoch_batch)

    carry = (params, opt_state, prepared.noise_var)
    (params, opt_state, _), metrics = jax.lax.scan(run_epoch, carry, jax.random.split(k_epochs, config.update_epochs))
    return params, opt_state, {name: jnp.mean(value) for name, value in metrics.items()}


def two_phase_update(setup: Setup, prepared: Prepared, params, opt_state, k_epochs: jax.Array):
    """``model_epochs`` > 0: update_epochs epochs of J's actor-critic part on the rollout's
    policy inputs (the model fixed), then model_epochs epochs of its model part (skipped when
    the imputer has no parameters), each part with its own Adam state."""
    config, agent = setup.config, setup.agent
    actor_critic_step = sgd_step_on(setup, "actor_critic", lambda *args: actor_critic_loss(agent, config, *args))
    model_step = sgd_step_on(setup, "imputer", lambda *args: model_loss(agent, config, *args))

    def run_actor_critic_epoch(carry, key):
        epoch_batch = prepared.batch
        if config.recompute_advantages == "epoch":
            out = act_on_stored(agent, carry[0], epoch_batch.transitions.policy_input)
            epoch_batch = with_fresh_advantages(setup, prepared, carry[0], epoch_batch, out)
        return epoch(setup, actor_critic_step, carry, key, epoch_batch)

    def run_model_epoch(carry, key):
        epoch_batch = prepared.batch
        if setup.refilter_per_epoch:
            epoch_batch = refiltered(setup, carry[0], epoch_batch, prepared.noise_var)
        return epoch(setup, model_step, carry, key, epoch_batch)

    # Both phases shuffle from the joint update's epoch keys: the actor-critic's epochs are
    # the joint ones, and so are the model's when model_epochs = update_epochs.
    carry = (params, opt_state, prepared.noise_var)
    carry, ac_metrics = jax.lax.scan(run_actor_critic_epoch, carry, jax.random.split(k_epochs, config.update_epochs))
    metrics = {name: jnp.mean(value) for name, value in ac_metrics.items()}
    metrics["model_nll"] = jnp.zeros(())  # no model: no model loss, as in joint updates
    if setup.has_model:
        carry, model_metrics = jax.lax.scan(run_model_epoch, carry, jax.random.split(k_epochs, config.model_epochs))
        metrics["model_nll"] = jnp.mean(model_metrics["model_nll"])
        # √(mean ‖∇ actor-critic‖² + mean ‖∇ model‖²): the joint ‖∇J‖ when each phase
        # takes one step, as the two parts' gradients are disjoint
        squares = [jnp.mean(m["grad_norm"] ** 2) for m in (ac_metrics, model_metrics)]
        metrics["grad_norm"] = jnp.sqrt(squares[0] + squares[1])
        skipped = [m["skipped_steps"] for m in (ac_metrics, model_metrics)]
        metrics["skipped_steps"] = (skipped[0].sum() + skipped[1].sum()) / (skipped[0].size + skipped[1].size)
    params, opt_state, _ = carry
    return params, opt_state, metrics


def kfac_update(setup: Setup, prepared: Prepared, params, opt_state, key: jax.Array):
    """``optimizer=kfac`` (ACKTR): one natural-gradient step of J on the whole batch
    (``bippo_jax.kfac``; validate sets one epoch of one minibatch, where PPO's clipped
    surrogate has the policy gradient's gradient, the ratio being 1)."""
    config, agent = setup.config, setup.agent
    k_curvature, k_entropy = jax.random.split(key)
    loss = lambda *args: minibatch_loss(agent, config, *args)  # noqa: E731
    grads, metrics, metrics["grad_norm"] = gradients(
        loss, config.max_grad_norm, params, prepared.batch, prepared.noise_var, k_entropy
    )
    step_size = step_size_schedule(config, 1)
    stepped = kfac.natural_step(
        setup.kfac, config.kfac_kl_clip, step_size, params, opt_state, prepared.batch, grads, k_curvature
    )[:2]
    (params, opt_state), metrics["skipped_steps"] = finite_step(grads, stepped, (params, opt_state))
    return params, opt_state, metrics


def learner(setup: Setup) -> Callable[..., Any]:
    """The update's learning phase for this config, chosen once: ``joint_update``,
    ``two_phase_update`` or ``kfac_update``, each ``(setup, prepared, params, opt_state,
    key) -> (params, opt_state, metrics)``."""
    if setup.config.optimizer == "kfac":
        return kfac_update
    return two_phase_update if setup.two_phase else joint_update


# --- finish -------------------------------------------------------------------------------


def maybe_evaluate(setup: Setup, state: TrainState, params, norm, update, key):
    """The evaluation when ``update`` is due (1, every eval_every, the last), else the carried one.

    Under ``vmap`` (seeds, settings) a ``lax.cond`` whose predicate is batched becomes a
    select that runs the evaluation after *every* update; ``run``'s ``first_update``
    keeps ``update`` unbatched so that the cond stays a cond.
    """
    config = setup.config
    if config.eval_every == 0:
        return state.eval_return
    due = (update == 1) | (update % config.eval_every == 0) | (update == config.num_updates)
    return jax.lax.cond(
        due,
        lambda: evaluate(
            setup.env,
            setup.agent,
            params,
            norm,
            state.setting,
            key,
            config.num_eval_envs,
            config.episode_length,
            config.deterministic_eval,
        ),
        lambda: state.eval_return,
    )


def finish(
    setup: Setup,
    state: TrainState,
    collected: Collected,
    prepared: Prepared,
    learned: tuple,
    scheduled_update,
    k_eval: jax.Array,
    key: jax.Array,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """The normalizer absorbs the rollout's observed entries (unless it did before the
    update) and the carried states follow it into its units; the evaluation when due; the
    update's metrics; the next state, which carries ``key``."""
    config = setup.config
    params, opt_state, sgd_metrics = learned
    norm, env_carry = prepared.norm, prepared.env
    if not config.normalize_before_update:
        norm = update_normalizer(setup, state.norm, prepared.transitions)
        env_carry = env_carry._replace(agent_state=renormalize_states(setup, env_carry.agent_state, state.norm, norm))
    update = state.update + 1
    schedule = update if scheduled_update is None else scheduled_update  # the same number, maybe unbatched
    eval_return = maybe_evaluate(setup, state, params, norm, schedule, k_eval)
    # Episodes end in bursts (all envs start together): between bursts, report the last.
    episodes = collected.episodes
    last_return = jnp.where(
        episodes.count > 0, episodes.return_sum / jnp.maximum(episodes.count, 1.0), state.last_return
    )
    t = prepared.transitions
    metrics = dict(sgd_metrics)
    metrics.update(
        env_steps=update * config.steps_per_update,
        episode_return=last_return,
        episodes=episodes.count,
        imputation_mse=jnp.mean(t.imputation_sq_error),
        belief_fallbacks=jnp.mean(t.belief_fallback),
        missing_fraction=1.0 - jnp.mean(t.inp.mask.astype(jnp.float32)),
        eval_return=eval_return,
        params_finite=all_finite(params),
        imputer_state_finite=all_finite(env_carry.agent_state),
    )
    next_state = TrainState(
        params=params,
        opt_state=opt_state,
        norm=norm,
        env=env_carry,
        setting=state.setting,
        key=key,
        update=update,
        last_return=last_return,
        eval_return=eval_return,
        reward_stats=prepared.reward_stats,
        discounted_return=prepared.discounted_return,
    )
    return next_state, {name: metrics[name] for name in metric_names(config)}


class UpdateKeys(NamedTuple):
    """The keys of one update, split from the state's: the next state's, then each phase's."""

    next: jax.Array
    rollout: jax.Array
    epochs: jax.Array
    eval: jax.Array
    bootstrap: jax.Array


def update_keys(key: jax.Array) -> UpdateKeys:
    return UpdateKeys(*jax.random.split(key, 5))


def step_with_rollout(setup: Setup, learn, state: TrainState, scheduled_update=None):
    """One update: collect, make_batch, ``learn`` (``learner(setup)``), finish. Returns (next
    state, metrics, the rollout it learned from), for a tool that feeds that rollout to
    another update (``benchmarks/brax_parity.py``)."""
    keys = update_keys(state.key)
    collected = collect(setup, state, keys.rollout, keys.bootstrap)
    prepared = make_batch(setup, state, collected, keys.bootstrap)
    learned = learn(setup, prepared, state.params, state.opt_state, keys.epochs)
    next_state, metrics = finish(setup, state, collected, prepared, learned, scheduled_update, keys.eval, keys.next)
    return next_state, metrics, collected


def update_step(setup: Setup, learn, progress_fn, state: TrainState, scheduled_update=None):
    """``step_with_rollout``'s (next state, metrics), reported to ``progress_fn`` if given."""
    next_state, metrics, _ = step_with_rollout(setup, learn, state, scheduled_update)
    if progress_fn is not None:
        jax.debug.callback(progress_fn, metrics)
    return next_state, metrics
