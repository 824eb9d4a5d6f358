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

from bippo_jax import corruption, normalization, parallel, update
from bippo_jax.agent import Agent
from bippo_jax.config import Config, validate
from bippo_jax.envs import env_from_config, observation_size
from bippo_jax.methods import make_imputer
from bippo_jax.networks import CONFIG_KEYS, ActorCritic
from bippo_jax.objective import (  # noqa: F401  (re-exported: the trainer's public names)
    Batch,
    minibatch_loss,
    sequence_advantages,
)
from bippo_jax.rollout import Corruption, reset
from bippo_jax.update import (  # noqa: F401  (re-exported)
    EVAL_METRIC,
    FAILURE_ORDER,
    HEALTH_METRICS,
    LOSS_METRICS,
    METRIC_NAMES,
    TrainState,
    all_finite,
    make_optimizer,
    metric_names,
    step_size_schedule,
)


def make_agent(config: Config, obs_dim: int, action_dim: int) -> Agent:
    networks = config.section("networks")
    actor_critic = ActorCritic(action_dim=action_dim, **{arg: networks[key] for arg, key in CONFIG_KEYS.items()})
    return Agent(
        imputer=make_imputer(config),
        actor_critic=actor_critic,
        obs_dim=obs_dim,
        action_dim=action_dim,
        sequence_unroll=config.lstm_unroll,
    )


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
    setup: update.Setup  # what the update's phases read (bippo_jax.update)
    # (state, scheduled update or None) -> (state, metrics): one update, what ``run`` scans
    # (``scan_updates``); for loops that carry more than the state (the protocol's ``update``
    # model selection keeps the best parameters after every update)
    step: Callable[..., tuple[TrainState, dict[str, jax.Array]]]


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
    setup = update.make_setup(config, env, agent, split_envs)
    update_step = functools.partial(update.update_step, setup, update.learner(setup), progress_fn)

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
        state = TrainState(
            params=params,
            opt_state=None,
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
        return state._replace(opt_state=update.init_opt_state(setup, params, state, jax.random.fold_in(k_run, 1)))

    run_updates = functools.partial(scan_updates, update_step)
    run = OneSignature(jax.jit(run_updates, static_argnums=1), run_arguments, static_argnums=(1,))
    return Trainer(
        init=jit_one_signature(config, init_state), run=run, agent=agent, env=env, setup=setup, step=update_step
    )


def scan_updates(update_step, state: TrainState, num_updates: int, first_update=None, num_active=None):
    """``num_updates`` of ``update_step`` in one ``lax.scan`` (see ``make_trainer``'s ``run``).

    ``state`` is whatever ``update_step(state, scheduled_update)`` carries: the TrainState,
    or a tuple holding it and more (``bippo_jax.evaluate``'s per-update model selection)."""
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
    """``run``'s arguments in one spelling: the update numbers as int32 arrays."""
    # As in jit_one_signature: a Python int (weakly typed) and an int32 array are two jit
    # signatures, each a compile of the whole update; here they are one (None stays None).
    as_int32 = [None if x is None else jnp.asarray(x, jnp.int32) for x in (first_update, num_active)]
    return (state, num_updates, *as_int32)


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
