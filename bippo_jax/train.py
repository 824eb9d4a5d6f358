"""The trainer: ``make_train(config) -> train_fn``, one jitted program per training run.

One call of ``train_fn(key, eta, sigma)`` is the whole run: ``lax.scan`` over updates, each

  1. rollout: num_envs environments × unroll_length steps (``rollout.rollout``), storing
     the agent state at every seq_len-step sequence start;
  2. GAE on the stored values (``losses.gae``: over the whole rollout, or restarted
     every ``advantage_horizon`` steps as Brax's PPO does; ``recompute_advantages`` redoes
     it with the current V before every epoch or inside every minibatch);
  3. update_epochs passes of num_minibatches minibatches of whole sequences: the agent
     re-runs every sequence from its stored start with the *current* parameters (BI-PPO
     re-filters its beliefs: Algorithm 1, line 14) and J = −L^policy + λv L^value −
     λp L̂^model − c_H H is minimized with Adam (``model_epochs`` > 0: first the
     actor-critic's part alone on the rollout's own policy inputs, the model fixed, then
     model_epochs epochs of the model's part alone, each part with its own Adam state);
  4. the observation normalizer absorbs the rollout's observed entries, and carried
     agent states are mapped to the new coordinates (``normalize_before_update``: before
     step 3, which then re-runs the batch in the new coordinates, as Brax's PPO does).

``jax.vmap(train_fn)(keys)`` trains several seeds at once; η and σ are array arguments,
so ``jax.vmap(train_fn, in_axes=(None, 0))(key, etas)`` trains a robustness curve.

``make_trainer(config)`` exposes the same program in two pieces for host code that must
stop between updates (checkpoints, resume): ``init(key, eta, sigma) -> TrainState`` and
``run(state, n, first_update=None) -> (state, metrics [n])``, a ``lax.scan`` of the very
same update step, so ``run(run(init(key), a), b)`` continues the random stream exactly where
one scan of a + b updates would be.

Command line: ``python -m bippo_jax.train env=ant eta=0.3`` (see ``bippo_jax.cli``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from bippo_jax import corruption, losses, normalization, parallel, policy
from bippo_jax.agent import Agent, AgentOutput
from bippo_jax.config import Config, validate
from bippo_jax.envs import env_from_config, observation_size
from bippo_jax.methods import make_imputer
from bippo_jax.networks import ActorCritic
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
    reset,
    rollout,
)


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


class Batch(NamedTuple):
    """Sequences for the update, batch-major: [N, L, ...] (start_state [N, ...])."""

    transitions: Transition
    start_state: Any
    advantages: jax.Array
    targets: jax.Array
    # [N, L, ...] the imputer state entering every step, when the epoch re-filtered the
    # whole batch at its start (``refilter=epoch``); None: each minibatch replays its own.
    # With ``recompute_advantages=minibatch`` it has one more step (see next_inp).
    step_states: Any = None
    # ``recompute_advantages=minibatch`` only: the rewards the update learns from [N, L]
    # (scaled, maybe normalized) and the input of the step after each sequence [N, ...],
    # which the minibatch's forward pass runs one step further for its bootstrap V. With
    # ``model_epochs`` > 0 the actor-critic phase runs on stored policy inputs, so it is the
    # policy input of that step instead (next_policy_input), and next_inp stays None.
    rewards: jax.Array | None = None
    next_inp: Any = None
    next_policy_input: Any = None


LOSS_METRICS = ("policy_objective", "value_loss", "model_nll", "entropy", "approx_kl", "clip_fraction")
METRIC_NAMES = (
    ("env_steps", "episode_return", "episodes") + LOSS_METRICS + ("imputation_mse", "missing_fraction", "grad_norm")
)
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


def make_agent(config: Config, obs_dim: int, action_dim: int) -> Agent:
    actor_critic = ActorCritic(
        action_dim=action_dim,
        hidden=config.hidden_size,
        share_first_layer=config.share_first_layer,
        init_log_std=config.init_log_std,
        policy=config.policy,
        policy_layers=config.policy_layers,
        value_layers=config.value_layers,
        value_hidden=config.value_hidden_size,
        activation=config.activation,
        weight_init=config.actor_critic_init,
    )
    return Agent(imputer=make_imputer(config), actor_critic=actor_critic, obs_dim=obs_dim, action_dim=action_dim)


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


def _to_sequences(x: jax.Array) -> jax.Array:
    """[C, L, B, ...] -> [C·B, L, ...]: one row per stored sequence."""
    x = jnp.swapaxes(x, 1, 2)
    return x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])


@jax.named_scope("minibatch_loss")
def minibatch_loss(agent: Agent, config: Config, params, batch: Batch, noise_var: jax.Array, key: jax.Array):
    """J's two parts on one minibatch of sequences: (terms [2], metrics) with terms =
    (−L^policy + λv L^value − c_H H, −λp L̂^model), J = their sum. ``key`` draws the
    entropy estimate."""
    t = batch.transitions
    inputs = update_inputs(batch)
    if batch.step_states is None:
        _, out = jax.vmap(agent.replay, in_axes=(None, 0, 0, None))(params, batch.start_state, inputs, noise_var)
    else:
        out = jax.vmap(agent.parallel_steps, in_axes=(None, 0, 0, None))(params, batch.step_states, inputs, noise_var)
    advantages, targets = batch.advantages, batch.targets
    if batch.next_inp is not None:  # recompute_advantages=minibatch: GAE from this pass's own V
        advantages, targets = sequence_advantages(config, batch, jax.lax.stop_gradient(out.value))
        out = jax.tree.map(lambda x: x[:, :-1], out)  # the bootstrap step has no loss
    return loss_terms(config, out, t, advantages, targets, key)


def loss_terms(config: Config, out, t: Transition, advantages, targets, key: jax.Array):
    """(terms [2], metrics) of J from the agent's outputs on a minibatch [N, L]: terms =
    (−L^policy + λv L^value − c_H H, −λp L̂^model)."""
    log_prob = policy.distribution(out.loc, out.log_std).log_prob(t.action)
    entropy = policy.entropy(config.policy, out.loc, out.log_std, key).mean()
    advantages = losses.normalize_advantages(advantages)
    policy_objective, approx_kl, clip_fraction = losses.clipped_surrogate(
        log_prob, t.log_prob, advantages, config.clip_eps
    )
    value_term = losses.value_loss(out.value, targets)
    model_log_lik = -jnp.mean(out.imputation.loss)
    actor_critic = losses.actor_critic_objective(
        policy_objective, value_term, entropy, config.value_coef, config.entropy_coef
    )
    terms = jnp.stack([actor_critic, -config.model_coef * model_log_lik])
    metrics = dict(
        policy_objective=policy_objective,
        value_loss=value_term,
        model_nll=-model_log_lik,
        entropy=entropy,
        approx_kl=approx_kl,
        clip_fraction=clip_fraction,
    )
    return terms, metrics


def actor_critic_loss(agent: Agent, config: Config, params, batch: Batch, noise_var: jax.Array, key: jax.Array):
    """J's actor-critic part alone, (terms [1], metrics), on the policy inputs the rollout
    stored (``model_epochs`` > 0: the model is held fixed in this phase, so these are the
    beliefs re-filtering would give). With ``recompute_advantages=minibatch`` it acts one
    step further, on the policy input after each sequence, for GAE from its own V."""
    policy_input = batch.transitions.policy_input
    if batch.next_policy_input is not None:
        policy_input = with_next_step(policy_input, batch.next_policy_input)
    out = act_on_stored(agent, params, policy_input)
    advantages, targets = batch.advantages, batch.targets
    if batch.next_policy_input is not None:
        advantages, targets = sequence_advantages(config, batch, jax.lax.stop_gradient(out.value))
        out = jax.tree.map(lambda x: x[:, :-1], out)  # the bootstrap step has no loss
    terms, metrics = loss_terms(config, out, batch.transitions, advantages, targets, key)
    del metrics["model_nll"]  # the model phase's
    return terms[:1], metrics


def act_on_stored(agent: Agent, params, policy_input) -> AgentOutput:
    """π and V on the policy inputs the rollout stored, [N, L, ...] (the imputer not run)."""
    return jax.vmap(jax.vmap(agent.act_on, in_axes=(None, 0)), in_axes=(None, 0))(params, policy_input)


def model_loss(agent: Agent, config: Config, params, batch: Batch, noise_var: jax.Array, key: jax.Array):
    """J's model part alone, (terms [1], metrics) (``model_epochs`` > 0): −λp L̂^model on the
    minibatch re-filtered with the current imputer parameters. The actor-critic's outputs
    on the way are unused, and XLA drops them."""
    terms, metrics = minibatch_loss(agent, config, params, batch, noise_var, key)
    return terms[1:], {"model_nll": metrics["model_nll"]}


def update_inputs(batch: Batch):
    """The inputs the update re-runs each sequence over [N, L(+1), ...]: the stored steps,
    and with ``recompute_advantages=minibatch`` the step after the sequence as well."""
    if batch.next_inp is None:
        return batch.transitions.inp
    return with_next_step(batch.transitions.inp, batch.next_inp)


def with_next_step(sequences, following):
    """[N, L, ...] sequences and the step after each [N, ...] -> [N, L + 1, ...]."""
    return jax.tree.map(lambda x, nxt: jnp.concatenate([x, nxt[:, None]], axis=1), sequences, following)


def sequence_advantages(config: Config, batch: Batch, values: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(Â, V targets) [N, L] by GAE inside each sequence, from ``values`` [N, L + 1]: V at its
    L steps and at the step after it, the bootstrap (``recompute_advantages=minibatch``).

    The sequence starts at a multiple of the GAE window (validate: the window divides
    seq_len), so its windows are the rollout's and the result equals ``losses.gae`` over the
    whole rollout with the same V (tested); only V comes from the current parameters.
    """
    t = batch.transitions
    time_major = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [N, L] <-> [L, N]
    advantages, targets = config_gae(
        config,
        time_major(batch.rewards),
        time_major(values[:, :-1]),
        values[:, -1],
        time_major(t.termination),
        time_major(t.truncation),
    )
    return time_major(advantages), time_major(targets)


def config_gae(config: Config, rewards, values, bootstrap, terminations, truncations):
    """``losses.gae`` over a time-major segment with the config's γ, λ, window and estimator."""
    return losses.gae(
        rewards,
        values,
        bootstrap,
        terminations,
        truncations,
        config.gamma,
        config.gae_lambda,
        window=config.advantage_horizon or None,
        estimator=config.advantage_estimator,
    )


def gradients(loss_fn: Callable[..., Any], max_grad_norm: float, params, *args):
    """(∇J, metrics, ‖∇J‖) with J = the sum of ``loss_fn``'s terms; with a finite
    ``max_grad_norm`` each term's gradient is clipped to it on its own
    (``losses.clip_each_by_global_norm``). The per-term gradients come from one backward
    pass vmapped over the two cotangents."""
    if max_grad_norm == float("inf"):
        (_, metrics), grads = jax.value_and_grad(lambda p: _summed(loss_fn(p, *args)), has_aux=True)(params)
        return grads, metrics, optax.global_norm(grads)
    terms, pullback, metrics = jax.vjp(lambda p: loss_fn(p, *args), params, has_aux=True)
    (per_term,) = jax.vmap(pullback)(jnp.eye(terms.shape[0], dtype=terms.dtype))
    split = [jax.tree.map(lambda g, k=k: g[k], per_term) for k in range(terms.shape[0])]
    joint_norm = optax.global_norm(jax.tree.map(lambda g: g.sum(0), per_term))
    return losses.clip_each_by_global_norm(split, max_grad_norm), metrics, joint_norm


def _summed(terms_and_metrics):
    terms, metrics = terms_and_metrics
    return terms.sum(), metrics


def normalize_rewards(rewards, dones, stats, discounted_return, gamma, clip=10.0):
    """Scales rewards [T, B] by the running std of the discounted return (Baselines' VecNormalize).

    R_t = γ R_{t−1} + r_t (reset after a done step); r̃_t = clip(r_t / std(R), ±clip).
    The paper trains on normalized rewards so that J's three terms share one scale.
    Returns (r̃, updated statistics, R carried into the next rollout).
    """

    def accumulate(ret, inputs):
        reward, done = inputs
        ret = gamma * ret + reward
        return jnp.where(done, 0.0, ret), ret

    discounted_return, returns = jax.lax.scan(accumulate, discounted_return, (rewards, dones))
    stats = normalization.update_stats(stats, returns[..., None], jnp.ones(returns.shape + (1,), bool))
    scaled = jnp.clip(rewards / normalization.std(stats)[0], -clip, clip)
    return scaled, stats, discounted_return


def _env_splitter(config: Config) -> Callable[..., Any]:
    """``split(tree, axis=0)``: the env axis split over ``config.num_devices`` devices (identity on one)."""
    num_devices = parallel.resolve_num_devices(config.num_devices, config.num_envs)
    if num_devices == 1:
        return lambda tree, axis=0: tree
    mesh = parallel.make_mesh(num_devices)
    return lambda tree, axis=0: parallel.split_envs(tree, mesh, axis)


class Trainer(NamedTuple):
    """The training program in pieces (see ``make_trainer``)."""

    init: Callable[..., TrainState]  # (key, eta=None, sigma=None) -> TrainState
    # (state, n, first_update=None, num_active=None) -> (state, [n] metrics)
    run: Callable[..., tuple[TrainState, dict[str, jax.Array]]]
    agent: Agent
    env: Any


def raw_key(key: jax.typing.ArrayLike) -> jax.Array:
    """One run's PRNG key as its uint32[2] threefry data, whichever way the caller made it.

    JAX has two spellings of a key: ``jax.random.PRNGKey(seed)`` (uint32[2]) and the typed
    ``jax.random.key(seed)`` (a scalar of a key dtype), which its documentation now
    recommends. The trainer keeps the raw form (its state is checkpointed as plain arrays),
    so typed threefry keys are unwrapped here; anything else fails now, naming what it got,
    instead of as a shape error deep inside the environment's vmap. Under ``jax.vmap`` over
    seeds this sees one key.
    """
    key = jnp.asarray(key)
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        impl = str(jax.random.key_impl(key))
        if impl != "threefry2x32":
            raise TypeError(f"key: a {impl} key; the trainer takes threefry2x32 keys (jax.random.key(seed))")
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise TypeError(
            f"key: expected one PRNG key, jax.random.key(seed) or jax.random.PRNGKey(seed) (uint32[2]); "
            f"got {key.dtype}{list(key.shape)} (vmap over a leading axis for several seeds)"
        )
    return key


def setting_values(config: Config, eta=None, sigma=None) -> tuple[jax.Array, jax.Array]:
    """(η, σ) of one run as float32 arrays; None takes the config's value."""
    return (
        jnp.asarray(config.eta if eta is None else eta, jnp.float32),
        jnp.asarray(config.sigma if sigma is None else sigma, jnp.float32),
    )


def make_trainer(config: Config, progress_fn: Callable[[dict[str, Any]], None] | None = None) -> Trainer:
    """Builds the jitted pieces ``init(key, eta=None, sigma=None) -> TrainState`` and
    ``run(state, n, first_update=None, num_active=None) -> (state after n more updates,
    metrics)`` (``n`` static). ``first_update`` is ``state.update`` given separately: when the
    state is vmapped (seeds) but the number is not, the evaluation schedule stays unbatched
    and evaluations run only when due (see ``maybe_evaluate``); it must equal ``state.update``.
    ``num_active`` (a traced int, unbatched like ``first_update``): only the first
    ``num_active`` of the ``n`` updates run, the rest leave the state as it is and report
    zeros, so one compiled ``run`` serves chunks of any length up to ``n``.

    ``metrics`` maps each name in ``metric_names(config)`` to an array [n]. ``eta`` and
    ``sigma`` default to the config's values and may be traced (vmapped) arrays.
    ``progress_fn``, if given, is called on the host after every update with that
    update's metrics (numpy scalars; once per vmapped element) through
    ``jax.debug.callback``. Sizes are checked here, before anything is traced.

    Each piece compiles once per shape, whatever the arguments' spelling: ``init`` goes
    through ``jit_one_signature``, and ``run`` makes ``first_update`` and ``num_active``
    int32. ``init.program`` and ``run.program`` are the jitted programs; ``.lower`` lowers.
    """
    validate(config)
    env = env_from_config(config)
    split_envs = _env_splitter(config)
    obs_dim, action_dim = observation_size(env), env.action_size
    agent = make_agent(config, obs_dim, action_dim)
    # One Adam state for all parameters (the joint update), or one per phase (model_epochs > 0),
    # each annealed over its own gradient steps per update.
    optimizer = make_optimizer(config, config.update_epochs * config.num_minibatches)
    model_optimizer = (
        make_optimizer(config, config.model_epochs * config.num_minibatches) if config.model_epochs else optimizer
    )
    num_chunks = config.unroll_length // config.seq_len
    num_sequences = config.num_sequences
    minibatch_size = num_sequences // config.num_minibatches
    observes_clean = agent.imputer.observes_clean
    # An LSTM trains through its state, so its sequences are always unrolled whole.
    refilter_per_epoch = config.refilter == "epoch" and not agent.imputer.trains_through_state
    # refilter=rollout: the update reads the states the rollout carried into every step
    reads_rollout_states = config.refilter == "rollout" and not agent.imputer.trains_through_state
    loss_fn = functools.partial(minibatch_loss, agent, config)
    # model_epochs > 0: the update's two phases, each on its own part of the parameters with
    # its own Adam state. Methods whose imputer has no parameters (no model) skip the second.
    separate = config.model_epochs > 0
    model_phase = separate and bool(jax.tree.leaves(jax.eval_shape(agent.init, jax.random.PRNGKey(0))["imputer"]))

    def init_opt_state(params):
        if separate:
            return {
                "actor_critic": optimizer.init(params["actor_critic"]),
                "imputer": model_optimizer.init(params["imputer"]),
            }
        return optimizer.init(params)

    def update_normalizer(norm, transitions: Transition):
        if not config.normalize_observations:
            return norm
        if observes_clean:
            return normalization.update_stats(norm, transitions.raw_clean, jnp.ones_like(transitions.inp.mask))
        return normalization.update_stats(norm, transitions.raw_obs, transitions.inp.mask)

    def renormalize_states(states, old, new):  # [B, ...] carried imputer states into new units
        if not jax.tree.leaves(states):  # stateless methods carry ()
            return states
        return jax.vmap(agent.imputer.renormalize, in_axes=(0, None, None))(states, old, new)

    def in_new_units(transitions: Transition, start_states, env_carry: EnvCarry, old, new):
        """``normalize_before_update``: the rollout's inputs normalized with the ``new``
        statistics instead of ``old`` (missing slots stay 0), and the stored sequence starts
        [C, B, ...] and the states carried out of the rollout [B, ...] mapped into its units."""
        obs, clean_obs = normalized_observations(new, transitions.raw_obs, transitions.inp.mask, transitions.raw_clean)
        inp = transitions.inp._replace(obs=obs, clean_obs=clean_obs)
        if jax.tree.leaves(start_states):
            start_states = jax.vmap(renormalize_states, in_axes=(0, None, None))(start_states, old, new)
        env_carry = env_carry._replace(agent_state=renormalize_states(env_carry.agent_state, old, new))
        return transitions._replace(inp=inp), start_states, env_carry

    def sgd_step_on(part: str | None, part_loss):
        """A gradient step of ``params[part]`` (None: all parameters) on ``part_loss(params,
        minibatch, noise_var, key)``, with that part's Adam state (``model_epochs`` > 0 keeps
        one per part; the joint update one for all)."""
        part_optimizer = model_optimizer if part == "imputer" else optimizer
        own = lambda tree: tree if part is None else tree[part]  # noqa: E731
        with_own = lambda tree, value: value if part is None else tree | {part: value}  # noqa: E731

        def step(carry, inputs):
            minibatch, key = inputs
            params, opt_state, noise_var = carry
            grads, metrics, metrics["grad_norm"] = gradients(
                lambda p, *args: part_loss(with_own(params, p), *args),
                config.max_grad_norm,
                own(params),
                minibatch,
                noise_var,
                key,
            )
            updates, own_state = part_optimizer.update(grads, own(opt_state), own(params))
            params = with_own(params, optax.apply_updates(own(params), updates))
            return (params, with_own(opt_state, own_state), noise_var), metrics

        return step

    sgd_step = sgd_step_on(None, loss_fn)
    actor_critic_step = sgd_step_on("actor_critic", functools.partial(actor_critic_loss, agent, config))
    model_step = sgd_step_on("imputer", functools.partial(model_loss, agent, config))

    def epoch(carry, key, batch: Batch, step=sgd_step):
        k_permutation, k_minibatches = jax.random.split(key)
        permutation = jax.random.permutation(k_permutation, num_sequences)
        shuffled = jax.tree.map(
            lambda x: x[permutation].reshape((config.num_minibatches, minibatch_size) + x.shape[1:]), batch
        )
        return jax.lax.scan(step, carry, (shuffled, jax.random.split(k_minibatches, config.num_minibatches)))

    names = metric_names(config)

    def maybe_evaluate(state: TrainState, params, norm, update, key):
        """The evaluation when ``update`` is due (1, every eval_every, the last), else the carried one.

        Under ``vmap`` (seeds, settings) a ``lax.cond`` whose predicate is batched becomes a
        select that runs the evaluation after *every* update; ``run``'s ``first_update``
        keeps ``update`` unbatched so that the cond stays a cond.
        """
        if config.eval_every == 0:
            return state.eval_return
        due = (update == 1) | (update % config.eval_every == 0) | (update == config.num_updates)
        return jax.lax.cond(
            due,
            lambda: evaluate(
                env,
                agent,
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

    def update_step(state: TrainState, scheduled_update):
        key, k_rollout, k_epochs, k_eval, k_bootstrap = jax.random.split(state.key, 5)
        env_carry, transitions, start_states, episodes = rollout(
            env,
            agent,
            state.params,
            state.norm,
            state.setting,
            state.env,
            k_rollout,
            num_chunks,
            config.seq_len,
            keep_policy_input=separate,
            keep_state_before=reads_rollout_states,
        )
        env_carry, transitions = split_envs(env_carry), split_envs(transitions, axis=2)
        start_states = split_envs(start_states, axis=1)
        # The agent's step on the pending observation: its V bootstraps GAE (bootstrap_value),
        # and with model_epochs its policy input follows the last chunk (minibatch GAE).
        _, _, pending_out = act(agent, state.params, state.norm, state.setting, env_carry, k_bootstrap)
        bootstrap = pending_out.value

        def flat_time(x):  # [C, L, B, ...] -> [T, B, ...]
            return x.reshape((config.unroll_length,) + x.shape[2:])

        rewards = flat_time(transitions.env_reward) * config.reward_scaling
        dones = flat_time(transitions.termination + transitions.truncation) > 0
        reward_stats, discounted_return = state.reward_stats, state.discounted_return
        if config.normalize_rewards:
            rewards, reward_stats, discounted_return = normalize_rewards(
                rewards, dones, reward_stats, discounted_return, config.gamma
            )

        def advantages_and_targets(values, bootstrap):  # values [T, B], bootstrap [B]
            terminations, truncations = flat_time(transitions.termination), flat_time(transitions.truncation)
            return config_gae(config, rewards, values, bootstrap, terminations, truncations)

        advantages, targets = advantages_and_targets(flat_time(transitions.value), bootstrap)

        # The statistics the update sees: the rollout's, or (normalize_before_update, as Brax)
        # the ones that include it, with the batch and every carried state in their units.
        update_norm = state.norm
        if config.normalize_before_update:
            update_norm = update_normalizer(state.norm, transitions)
            transitions, start_states, env_carry = in_new_units(
                transitions, start_states, env_carry, state.norm, update_norm
            )
        noise_var = noise_variance(update_norm, state.setting.sigma)

        def chunked(x):  # [T, B] -> [C, L, B]
            return x.reshape((num_chunks, config.seq_len) + x.shape[1:])

        def from_sequences(x):  # [C·B, L] -> [T, B], the inverse of _to_sequences(chunked(.))
            x = x.reshape((num_chunks, -1, config.seq_len))
            return jnp.swapaxes(x, 1, 2).reshape((config.unroll_length, -1))

        def with_fresh_advantages(params, batch: Batch, noise_var) -> Batch:
            """Â and V targets from V under the current parameters (``recompute_advantages``).

            The whole batch is re-run forward (for BI: re-filtered) from its stored start
            states, and the bootstrap value too, then GAE as after the rollout.
            """
            if separate:  # the actor-critic phase: the model is fixed, the stored inputs hold
                out = act_on_stored(agent, params, batch.transitions.policy_input)
            else:
                _, out = jax.vmap(agent.replay, in_axes=(None, 0, 0, None))(
                    params, batch.start_state, batch.transitions.inp, noise_var
                )
            fresh_bootstrap = bootstrap_value(agent, params, update_norm, state.setting, env_carry, k_bootstrap)
            values = jax.lax.stop_gradient(from_sequences(out.value))
            adv, tgt = advantages_and_targets(values, jax.lax.stop_gradient(fresh_bootstrap))
            return batch._replace(advantages=_to_sequences(chunked(adv)), targets=_to_sequences(chunked(tgt)))

        def policy_inputs_in_update_units(batch: Batch) -> Batch:
            """``model_epochs`` > 0 with ``normalize_before_update``: the rollout stored its
            policy inputs in the old units, so they are re-filtered once, forward only, in the
            update's, from the mapped starts under the rollout's model: the beliefs the joint
            update's first step re-filters. With ``recompute_advantages=minibatch`` one step
            past each sequence too, as the joint bootstrap step re-filters it (from this
            sequence's end, not from the next one's mapped start), which becomes
            next_policy_input."""
            _, out = jax.vmap(agent.replay, in_axes=(None, 0, 0, None))(
                jax.lax.stop_gradient(state.params), batch.start_state, update_inputs(batch), noise_var
            )
            policy_input = (out.imputation.state, out.imputation.extra)
            steps = jax.tree.map(lambda x: x[:, : config.seq_len], policy_input)
            batch = batch._replace(transitions=batch.transitions._replace(policy_input=steps))
            if batch.next_inp is None:
                return batch
            after = jax.tree.map(lambda x: x[:, config.seq_len], policy_input)
            return batch._replace(next_inp=None, next_policy_input=after)

        batch = Batch(
            transitions=jax.tree.map(_to_sequences, transitions),
            start_state=jax.tree.map(lambda x: x.reshape((num_sequences,) + x.shape[2:]), start_states),
            advantages=_to_sequences(chunked(advantages)),
            targets=_to_sequences(chunked(targets)),
        )

        def following(stored, pending):  # stored [C, L, B, ...], pending [B, ...] -> [C·B, ...]
            """What comes after each sequence: the next sequence's first step, or after the
            last chunk the pending one (the input bootstrap_value acts on, or its state)."""
            return jax.tree.map(
                lambda x, p: jnp.concatenate([x[1:, 0], p[None]]).reshape((num_sequences,) + p.shape[1:]),
                stored,
                pending,
            )

        if config.recompute_advantages == "minibatch":
            batch = batch._replace(rewards=_to_sequences(chunked(rewards)))
            if separate and not config.normalize_before_update:
                # The actor-critic phase acts on stored policy inputs: the pending one is the
                # imputer's output on the pending observation, as the next rollout step would
                # store it (the model is the rollout's until the model phase; the normalizer too).
                pending_policy = (pending_out.imputation.state, pending_out.imputation.extra)
                batch = batch._replace(next_policy_input=following(transitions.policy_input, pending_policy))
            else:
                pending = agent_input(env_carry, update_norm, k_bootstrap)
                batch = batch._replace(next_inp=following(transitions.inp, pending))
        if separate and config.normalize_before_update:
            batch = policy_inputs_in_update_units(batch)
        if reads_rollout_states:
            # The states the rollout carried into each step: what refiltering with the rollout's
            # parameters would give (validate keeps their units, normalize_before_update=false),
            # and, for minibatch GAE, the state entering the step after each sequence.
            step_states = batch.transitions.state_before
            if batch.next_inp is not None:
                after = following(transitions.state_before, env_carry.agent_state)
                step_states = with_next_step(step_states, after)
            batch = batch._replace(step_states=step_states, transitions=batch.transitions._replace(state_before=None))
        assert batch.advantages.shape == (num_sequences, config.seq_len), batch.advantages.shape

        def refiltered(params, batch: Batch, noise_var) -> Batch:
            """The state entering every step, from each sequence's stored start, under the
            epoch's starting parameters (forward only): ``refilter=epoch``."""
            _, states = jax.vmap(agent.states_before, in_axes=(None, 0, 0, None))(
                jax.lax.stop_gradient(params), batch.start_state, update_inputs(batch), noise_var
            )
            return batch._replace(step_states=states)

        def run_epoch(carry, key):  # carry = (params, opt_state, noise_var)
            epoch_batch = batch
            if config.recompute_advantages == "epoch":
                epoch_batch = with_fresh_advantages(carry[0], epoch_batch, noise_var)
            if refilter_per_epoch:
                epoch_batch = refiltered(carry[0], epoch_batch, noise_var)
            return epoch(carry, key, epoch_batch)

        def run_actor_critic_epoch(carry, key):  # model_epochs > 0, phase 1
            epoch_batch = batch
            if config.recompute_advantages == "epoch":
                epoch_batch = with_fresh_advantages(carry[0], epoch_batch, noise_var)
            return epoch(carry, key, epoch_batch, actor_critic_step)

        def run_model_epoch(carry, key):  # model_epochs > 0, phase 2
            epoch_batch = refiltered(carry[0], batch, noise_var) if refilter_per_epoch else batch
            return epoch(carry, key, epoch_batch, model_step)

        carry = (state.params, state.opt_state, noise_var)
        if not separate:
            carry, sgd_metrics = jax.lax.scan(run_epoch, carry, jax.random.split(k_epochs, config.update_epochs))
            sgd_metrics = {name: jnp.mean(value) for name, value in sgd_metrics.items()}
        else:
            # Both phases shuffle from the joint update's epoch keys: the actor-critic's epochs
            # are the joint ones, and so are the model's when model_epochs = update_epochs.
            carry, ac_metrics = jax.lax.scan(
                run_actor_critic_epoch, carry, jax.random.split(k_epochs, config.update_epochs)
            )
            sgd_metrics = {name: jnp.mean(value) for name, value in ac_metrics.items()}
            sgd_metrics["model_nll"] = jnp.zeros(())  # no model: no model loss, as in joint updates
            if model_phase:
                carry, model_metrics = jax.lax.scan(
                    run_model_epoch, carry, jax.random.split(k_epochs, config.model_epochs)
                )
                sgd_metrics["model_nll"] = jnp.mean(model_metrics["model_nll"])
                # √(mean ‖∇ actor-critic‖² + mean ‖∇ model‖²): the joint ‖∇J‖ when each phase
                # takes one step, as the two parts' gradients are disjoint
                squares = [jnp.mean(m["grad_norm"] ** 2) for m in (ac_metrics, model_metrics)]
                sgd_metrics["grad_norm"] = jnp.sqrt(squares[0] + squares[1])
        params, opt_state, _ = carry

        norm = update_norm
        if not config.normalize_before_update:
            norm = update_normalizer(state.norm, transitions)
            env_carry = env_carry._replace(agent_state=renormalize_states(env_carry.agent_state, state.norm, norm))

        update = state.update + 1
        schedule = update if scheduled_update is None else scheduled_update  # the same number, maybe unbatched
        eval_return = maybe_evaluate(state, params, norm, schedule, k_eval)
        # Episodes end in bursts (all envs start together): between bursts, report the last.
        last_return = jnp.where(
            episodes.count > 0, episodes.return_sum / jnp.maximum(episodes.count, 1.0), state.last_return
        )
        metrics = dict(sgd_metrics)
        metrics.update(
            env_steps=update * config.steps_per_update,
            episode_return=last_return,
            episodes=episodes.count,
            imputation_mse=jnp.mean(transitions.imputation_sq_error),
            missing_fraction=1.0 - jnp.mean(transitions.inp.mask.astype(jnp.float32)),
            eval_return=eval_return,
        )
        metrics.update(params_finite=all_finite(params), imputer_state_finite=all_finite(env_carry.agent_state))
        metrics = {name: metrics[name] for name in names}
        if progress_fn is not None:
            jax.debug.callback(progress_fn, metrics)
        new_state = TrainState(
            params=params,
            opt_state=opt_state,
            norm=norm,
            env=env_carry,
            setting=state.setting,
            key=key,
            update=update,
            last_return=last_return,
            eval_return=eval_return,
            reward_stats=reward_stats,
            discounted_return=discounted_return,
        )
        return new_state, metrics

    def init_state(key: jax.Array, eta: jax.Array, sigma: jax.Array) -> TrainState:
        # jit_one_signature hands over the key as uint32[2] and η, σ as float32
        k_params, k_mar, k_env, k_run = jax.random.split(key, 4)
        setting = Corruption(
            eta=eta,
            sigma=sigma,
            mar=corruption.init_mar_coefficients(k_mar, obs_dim, action_dim),
            burst_length=jnp.float32(config.burst_length) if config.mechanism == "burst" else None,
            mechanism=config.mechanism,
        )
        params = agent.init(k_params)
        return TrainState(
            params=params,
            opt_state=init_opt_state(params),
            norm=normalization.init_stats(obs_dim),
            env=split_envs(reset(env, agent, params, k_env, config.num_envs, setting)),
            setting=setting,
            key=k_run,
            update=jnp.zeros((), jnp.int32),
            last_return=jnp.zeros((), jnp.float32),
            eval_return=jnp.zeros((), jnp.float32),
            reward_stats=normalization.init_stats(1),
            discounted_return=split_envs(jnp.zeros((config.num_envs,))),
        )

    def run_updates(state: TrainState, num_updates: int, first_update=None, num_active=None):
        schedule = None if first_update is None else first_update + 1 + jnp.arange(num_updates, dtype=jnp.int32)
        if num_active is None:
            return jax.lax.scan(update_step, state, schedule, length=num_updates)
        # Slots from num_active on pass the state through with zero metrics, so chunks of every
        # length up to num_updates share one compiled program (a last, shorter chunk would
        # otherwise compile the whole update a second time). num_active is shared by vmapped
        # runs (unbatched), so the cond stays a branch, not a select that runs every update.
        skipped = jax.tree.map(
            lambda x: jnp.zeros(x.shape, x.dtype),
            jax.eval_shape(update_step, state, None if schedule is None else schedule[0])[1],
        )

        def slot_step(state: TrainState, slot_and_schedule):
            slot, scheduled_update = slot_and_schedule
            return jax.lax.cond(slot < num_active, update_step, lambda s, _: (s, skipped), state, scheduled_update)

        return jax.lax.scan(slot_step, state, (jnp.arange(num_updates, dtype=jnp.int32), schedule))

    def run_arguments(state: TrainState, num_updates: int, first_update=None, num_active=None):
        # As in jit_one_signature: a Python int (weakly typed) and an int32 array are two jit
        # signatures, each a compile of the whole update; here they are one (None stays None).
        as_int32 = [None if x is None else jnp.asarray(x, jnp.int32) for x in (first_update, num_active)]
        return (state, num_updates, *as_int32)

    run = OneSignature(jax.jit(run_updates, static_argnums=1), run_arguments, static_argnums=(1,))
    return Trainer(init=jit_one_signature(config, init_state), run=run, agent=agent, env=env)


def make_train(
    config: Config, progress_fn: Callable[[dict[str, Any]], None] | None = None
) -> Callable[..., tuple[TrainState, dict[str, jax.Array]]]:
    """Builds ``train_fn(key, eta=None, sigma=None) -> (final TrainState, metrics)``: one jitted
    program for the whole run, ``run(init(key, eta, sigma), num_updates)`` of ``make_trainer``.

    ``metrics`` maps each name in ``metric_names(config)`` to an array [num_updates]; the
    arguments and ``progress_fn`` are those of ``make_trainer``. Every spelling of the
    arguments runs the same compiled program: the key as ``jax.random.PRNGKey(seed)`` or
    ``jax.random.key(seed)``, η and σ as None (the config's), Python or NumPy floats, or
    float32 arrays. ``train_fn.lower(key, ...)`` lowers it ahead of time; ``train_fn.program``
    is the jitted program, which takes (uint32[2], float32, float32).
    """
    trainer = make_trainer(config, progress_fn)

    def run(key: jax.Array, eta: jax.Array, sigma: jax.Array):
        return trainer.run(trainer.init(key, eta, sigma), config.num_updates, 0)

    return jit_one_signature(config, run)


class OneSignature:
    """A jitted ``program`` behind a call that first gives its arguments one spelling:
    ``call(*args) = program(*canonical(*args))``. ``call.lower(*args)`` lowers the call ahead
    of time. It works under ``jax.vmap`` and ``jax.jit`` as the bare jit does.

    A class with ``__slots__``, not a function with attributes: ``jax.vmap`` (like every
    ``functools.wraps``) copies a function's ``__dict__`` onto its wrapper, so a ``lower``
    attribute would make ``jax.jit(jax.vmap(call)).lower(keys)`` lower the unbatched call.
    """

    __slots__ = ("program", "_canonical", "_static_argnums", "__weakref__")

    def __init__(self, program: Callable[..., Any], canonical: Callable[..., tuple], static_argnums: tuple = ()):
        self.program = program
        self._canonical = canonical
        self._static_argnums = static_argnums

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.program(*self._canonical(*args, **kwargs))

    def lower(self, *args: Any, **kwargs: Any) -> jax.stages.Lowered:
        return jax.jit(self, static_argnums=self._static_argnums).lower(*args, **kwargs)


def jit_one_signature(config: Config, fn: Callable[[jax.Array, jax.Array, jax.Array], Any]) -> OneSignature:
    """``fn(key, eta, sigma)`` jitted, behind ``call(key, eta=None, sigma=None)`` which gives it
    every spelling of its arguments as one: the key as uint32[2] (``raw_key``), η and σ as
    float32 (``setting_values``; None: the config's). ``call.program`` is the jitted ``fn``;
    ``call.lower`` lowers ``call`` ahead of time (see ``OneSignature``).
    """

    def canonical(key: jax.Array, eta: jax.Array | float | None = None, sigma: jax.Array | float | None = None):
        # jit keys its compiled programs on the arguments' types: a Python float (weakly typed),
        # a float32 array and None are three, and so are the two spellings of a key, each a
        # compile of the whole program (BI's train_fn: 85-96 s on a GPU). Here they are one.
        return (raw_key(key), *setting_values(config, eta, sigma))

    return OneSignature(jax.jit(fn), canonical)


def main(argv: list[str] | None = None) -> int:
    from bippo_jax.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
