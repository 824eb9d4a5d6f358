"""How each row of the throughput benchmark is measured (see ``throughput.py`` for the rows).

Every function builds one program, compiles it ahead of time and times the compiled call:
compile_s = trace + lower + XLA compile, run_s = wall time of the call (blocked until
ready). ``Sizes`` holds what the suites measure, at GPU sizes or the CPU's ``--tiny``.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import functools
import math
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# bippo_jax before any JAX computation: its import sizes XLA's CPU thread pool.
import bippo_jax  # noqa: F401  (import order)
from benchmarks import brax_ppo
from bippo_jax.config import Config, make_config, parse_overrides
from bippo_jax.corruption import init_mar_coefficients
from bippo_jax.envs import default_backend, make_env, observation_size
from bippo_jax.methods import StepInput
from bippo_jax.networks import ActorCritic
from bippo_jax.rollout import Corruption, draw_observation
from bippo_jax.train import make_agent, make_train

ETA, SIGMA = 0.3, 1.0  # the corruption of every measured run (MAR)


@dataclasses.dataclass(frozen=True)
class Sizes:
    """What the suites measure. ``steps_per_update``, ``num_minibatches`` and
    ``brax_batch_size`` fix the sample layout shared by our trainer and Brax's."""

    env: str
    num_envs: int
    num_envs_list: tuple[int, ...]
    tasks: tuple[str, ...]
    dims_num_envs: int
    filter_dims: tuple[int, ...]
    seeds: tuple[int, ...]
    seeds_num_envs: int
    steps: int  # ceiling: steps per env per call
    updates: int  # our trainer: updates per measured call (Brax: per epoch)
    steps_per_update: int
    num_minibatches: int
    brax_batch_size: int
    episode_length: int = 1000
    seq_len: int = 16  # our re-run sequences: the largest divisor of unroll_length up to this


GPU_SIZES = Sizes(
    env="ant",
    num_envs=4096,
    num_envs_list=(1024, 4096, 8192, 16384),
    tasks=("inverted_pendulum", "ant", "humanoid"),
    dims_num_envs=1024,
    filter_dims=(4, 11, 27, 64, 128, 244),
    seeds=(1, 4, 16),
    seeds_num_envs=1024,
    steps=200,
    updates=2,
    steps_per_update=327_680,  # Brax's Ant: 5 steps × 2048 batch × 32 minibatches
    num_minibatches=32,
    brax_batch_size=2048,
)
TINY_SIZES = Sizes(
    env="inverted_pendulum",
    num_envs=16,
    num_envs_list=(8, 16),
    tasks=("inverted_pendulum", "hopper"),
    dims_num_envs=8,
    filter_dims=(4, 27),
    seeds=(1, 2),
    seeds_num_envs=8,
    steps=200,
    updates=1,
    steps_per_update=256,
    num_minibatches=4,
    brax_batch_size=16,
)


# Set by ``benchmarks.throughput --compile-only``: ``time_compiled`` compiles (filling JAX's
# persistent compilation cache for a later process) and runs nothing. Several such processes
# can compile a suite's programs side by side on the host's cores while the device is idle.
COMPILE_ONLY = False


def time_compiled(fn: Callable, *args, min_seconds: float = 1.0, max_calls: int = 3) -> tuple[Any, float, float, float]:
    """(output, compile seconds, median seconds per call, first call's seconds).

    The compiled program is called once untimed first, as Brax's row is timed on an epoch
    after two warm-up epochs: a first call can also pay for loading the executable and the
    device's first allocations (on an H200 the oracle's train_fn, timed on its first call,
    took 1.16-1.21 s as its process's first program and 1.00 s after Brax's program had run
    in the same process; benchmarks/results/headline-h200-2026-12-21). Then it is called
    again while the timed calls took less than ``min_seconds`` in all (short programs: the
    median of up to ``max_calls`` calls; long ones once).

    Under ``COMPILE_ONLY`` nothing runs: the output is zeros of the program's output shapes
    and both times are NaN.
    """
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    if COMPILE_ONLY:
        zeros = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), compiled.out_info)
        return zeros, compile_s, math.nan, math.nan
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    first_call_s = time.perf_counter() - start
    durations: list[float] = []
    while not durations or (sum(durations) < min_seconds and len(durations) < max_calls):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        durations.append(time.perf_counter() - start)
    return out, compile_s, statistics.median(durations), first_call_s


def make_row(name, kind, env, num_envs, obs_dim, env_steps, compile_s, run_s, num_seeds=1, **extra) -> dict:
    return {
        "name": name,
        "kind": kind,
        "env": env,
        "num_envs": num_envs,
        "num_seeds": num_seeds,
        "obs_dim": obs_dim,
        "env_steps": env_steps,
        "run_s": run_s,
        "steps_per_s": env_steps / run_s,
        "steps_per_s_per_seed": env_steps / run_s / num_seeds,
        "compile_s": compile_s,
        "ratio_to_ceiling": None,
        "ratio_to_brax": None,
        **extra,
    }


@functools.cache
def env_dims(env_name: str, episode_length: int) -> tuple[int, int]:
    """(D, A) of a task, asked once per task (``envs.observation_size`` traces a reset)."""
    env = make_env(env_name, default_backend(env_name), episode_length)
    return observation_size(env), env.action_size


def parse_method(spec: str) -> tuple[str, dict[str, str]]:
    """``bi:refilter=epoch:seq_len=8`` -> ("bi", {"refilter": "epoch", "seq_len": "8"}): a method
    and config overrides on top of the benchmark's layout (a row's name is the whole spec)."""
    method, *settings = spec.split(":")
    return method, parse_overrides(settings)


def use_fresh_compilation_cache(prefix: str) -> None:
    """Points JAX's persistent compilation cache at a new folder of this process (removed
    at exit), so that compile_s measures compilation, not a hit from an earlier run."""
    cache_dir = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, cache_dir, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", cache_dir)


def add_trainer_size_arguments(parser: argparse.ArgumentParser) -> None:
    """--env, --num-envs, --tiny: where a trainer-row script measures (see ``trainer_sizes``)."""
    parser.add_argument("--env", default=None, help="task (default: the sizes' own, ant on the GPU)")
    parser.add_argument("--num-envs", type=int, default=None)
    parser.add_argument("--tiny", action="store_true", help="the CPU sizes")


def trainer_sizes(args: argparse.Namespace) -> tuple[Sizes, str, int]:
    sizes = TINY_SIZES if args.tiny else GPU_SIZES
    return sizes, args.env or sizes.env, args.num_envs or sizes.num_envs


def trainer_config(sizes: Sizes, method: str, env: str, num_envs: int) -> Config:
    """The gpu preset at the benchmark's sample layout (Brax's), for ``updates`` updates;
    ``method`` may carry overrides (``parse_method``)."""
    method, overrides = parse_method(method)
    if sizes.steps_per_update % num_envs:
        raise ValueError(f"steps per update {sizes.steps_per_update} do not split over {num_envs} envs")
    unroll = sizes.steps_per_update // num_envs
    seq_len = max(d for d in range(1, min(sizes.seq_len, unroll) + 1) if unroll % d == 0)
    # The preset's GAE windows where they divide the rollout (env counts other than 4096
    # change it), else one window; either way the same work to within a few flops.
    horizon = make_config({"preset": "gpu"}).advantage_horizon
    layout = dict(
        preset="gpu",
        env=env,
        method=method,
        mechanism="mar",
        eta=ETA,
        sigma=SIGMA,
        episode_length=sizes.episode_length,
        num_envs=num_envs,
        unroll_length=unroll,
        seq_len=seq_len,
        advantage_horizon=horizon if unroll % horizon == 0 else 0,
        num_minibatches=sizes.num_minibatches,
        total_steps=sizes.updates * sizes.steps_per_update,
        eval_every=0,
    )
    return make_config({**layout, **overrides})


def random_action_rollout(env, num_envs: int, num_steps: int, record: Callable = lambda state: state):
    """A function key -> ``record(state)`` after each of ``num_steps`` steps of the batched env
    (reset from the key's split) under uniform random actions in [-1, 1], stacked over steps."""

    def rollout(key):
        reset_key, action_key = jax.random.split(key)
        keys = jax.random.key_data(jax.random.split(reset_key, num_envs))
        actions = jax.random.uniform(action_key, (num_steps, num_envs, env.action_size), minval=-1, maxval=1)

        def step(state, action):
            state = env.step(state, action)
            return state, record(state)

        return jax.lax.scan(step, env.reset(keys), actions)[1]

    return rollout


def measure_ceiling(sizes: Sizes, env_name: str, num_envs: int, corrupt: bool) -> dict:
    env = make_env(env_name, default_backend(env_name), sizes.episode_length)
    obs_dim, action_dim = env_dims(env_name, sizes.episode_length)
    setting = Corruption(
        eta=jnp.float32(ETA),
        sigma=jnp.float32(SIGMA),
        mar=init_mar_coefficients(jax.random.PRNGKey(1), obs_dim, action_dim),
        mechanism="mar",
    )

    def run(key):
        k_reset, k_steps = jax.random.split(key)
        state = env.reset(jax.random.split(k_reset, num_envs))

        def step(carry, k):
            state, obs = carry
            k_action, k_obs = jax.random.split(k)
            action = jax.random.uniform(k_action, (num_envs, action_dim), minval=-1.0, maxval=1.0)
            state = env.step(state, action)
            if corrupt:  # x_{t+1} from s_{t+1} and (x_t, a_t), as the rollout draws it
                keep = jnp.ones_like(obs, bool)  # MAR reads neither the previous mask nor `first`
                obs, _ = draw_observation(k_obs, state.obs, obs, action, keep, state.done.astype(bool), setting)
            return (state, obs), None

        init = (state, jnp.zeros((num_envs, obs_dim)))
        (state, obs), _ = jax.lax.scan(step, init, jax.random.split(k_steps, sizes.steps))
        return jnp.sum(state.obs) + jnp.sum(obs)

    _, compile_s, run_s, first_call_s = time_compiled(run, jax.random.PRNGKey(0))
    name = "ceiling+corruption" if corrupt else "ceiling"
    return make_row(
        name, "ceiling", env_name, num_envs, obs_dim, sizes.steps * num_envs, compile_s, run_s,
        first_call_s=first_call_s,
    )  # fmt: skip


def measure_trainer(sizes: Sizes, method: str, env_name: str, num_envs: int, num_seeds: int = 1) -> dict:
    config = trainer_config(sizes, method, env_name, num_envs)
    start = time.perf_counter()
    train_fn = make_train(config)  # host set-up: the env, the sizes; nothing compiles yet
    make_s = time.perf_counter() - start
    key = jax.random.PRNGKey(config.seed)
    fn, arg = (train_fn, key) if num_seeds == 1 else (jax.vmap(train_fn), jax.random.split(key, num_seeds))
    (_, metrics), compile_s, run_s, first_call_s = time_compiled(fn, arg, max_calls=1)
    finite = bool(all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values()))
    steps = num_seeds * config.num_updates * config.steps_per_update
    obs_dim, _ = env_dims(env_name, config.episode_length)
    return make_row(
        method, "trainer", env_name, num_envs, obs_dim, steps, compile_s, run_s, num_seeds, finite=finite,
        make_train_s=make_s, first_call_s=first_call_s, config=config.to_dict(),
    )  # fmt: skip


def brax_settings(sizes: Sizes, env_name: str, num_envs: int) -> dict | None:
    """Brax's published Ant settings at the benchmark's sample layout: epochs of ``updates``
    training steps, the first WARMUP_EPOCHS of which compile and the last is measured (None
    where Brax's rollouts per update do not fit the env count or the layout)."""
    rollouts = sizes.brax_batch_size * sizes.num_minibatches
    if rollouts % num_envs or sizes.steps_per_update % rollouts:
        print(f"  brax_ppo skipped: its {rollouts} rollouts per update do not fit {num_envs} envs / the layout")
        return None
    return {
        **brax_ppo.PUBLISHED_ANT,
        "num_envs": num_envs,
        "batch_size": sizes.brax_batch_size,
        "num_minibatches": sizes.num_minibatches,
        "unroll_length": sizes.steps_per_update // rollouts,
        "episode_length": sizes.episode_length,
        "num_timesteps": (brax_ppo.WARMUP_EPOCHS + 1) * sizes.updates * sizes.steps_per_update,
        "num_evals": brax_ppo.WARMUP_EPOCHS + 2,
    }


def measure_brax(sizes: Sizes, env_name: str, num_envs: int) -> dict | None:
    settings = brax_settings(sizes, env_name, num_envs)
    if settings is None:
        return None
    result = brax_ppo.train(env_name, settings, run_evals=False)
    obs_dim, _ = env_dims(env_name, sizes.episode_length)
    return make_row(
        "brax_ppo", "brax", env_name, num_envs, obs_dim, result["measured_env_steps"], result["compile_s"],
        result["measured_env_steps"] / result["steps_per_s"], config=result["config"],
        epoch_walltimes_s=result["epoch_walltimes_s"], total_s=result["total_s"],
        steps_per_s_between_callbacks=result["steps_per_s_with_eval"],  # host time; no evals here
    )  # fmt: skip


def _random_inputs(key, shape: tuple[int, ...], obs_dim: int, action_dim: int) -> StepInput:
    k_obs, k_mask, k_action = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, shape + (obs_dim,))
    return StepInput(
        obs=obs,
        mask=jax.random.uniform(k_mask, shape + (obs_dim,)) >= ETA,
        clean_obs=obs,
        prev_action=jax.random.uniform(k_action, shape + (action_dim,), minval=-1.0, maxval=1.0),
        is_first=jnp.zeros(shape, bool),
    )


def measure_filter(config: Config, obs_dim: int, action_dim: int, env_label: str) -> list[dict]:
    """BI's imputer alone at the trainer's shapes: one rollout's and one update's filtering."""
    agent = make_agent(config, obs_dim, action_dim)
    params = agent.init(jax.random.PRNGKey(0))
    noise_var = jnp.full((obs_dim,), 1e-4)
    num_envs, unroll = config.num_envs, config.unroll_length
    minibatch = config.num_sequences // config.num_minibatches

    def imputer_step(p, state, inp):
        def first_layer(s):
            return agent.actor_critic.apply(p["actor_critic"], s, method=ActorCritic.first_layer)

        return agent.imputer.step(p["imputer"], state, inp, noise_var, first_layer)

    def starts(p, n):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), agent.initial_state(p))

    def rollout_filter(p, inputs):  # inputs [T, B, ...]
        def body(state, inp):
            state, imputation = jax.vmap(lambda s, i: imputer_step(p, s, i))(state, inp)
            return state, jnp.sum(imputation.extra) + jnp.sum(imputation.loss)

        final, out = jax.lax.scan(body, starts(p, num_envs), inputs)
        return jnp.sum(out) + jnp.sum(final.mean)

    def model_loss(imputer_params, p, inputs):  # inputs [N, L, ...]
        p = {**p, "imputer": imputer_params}

        def replay_one(state, sequence):  # as Agent.replay: states forward only, then all steps at once
            _, before = agent.states_before(jax.lax.stop_gradient(p), state, sequence, noise_var)
            return jax.vmap(lambda s, i: imputer_step(p, s, i))(before, sequence)

        _, imputation = jax.vmap(replay_one)(starts(p, minibatch), inputs)
        return jnp.mean(imputation.loss)

    def update_filter(p, inputs):  # inputs [num_minibatches, N, L, ...]: one epoch's minibatches
        def sgd(imputer_params, mb):
            grads = jax.grad(model_loss)(imputer_params, p, mb)
            return jax.tree.map(lambda a, g: a - 1e-6 * g, imputer_params, grads), None

        def epoch(imputer_params, _):
            return jax.lax.scan(sgd, imputer_params, inputs)[0], None

        final, _ = jax.lax.scan(epoch, p["imputer"], None, length=config.update_epochs)
        return final

    k_rollout, k_update = jax.random.split(jax.random.PRNGKey(1))
    rollout_inputs = _random_inputs(k_rollout, (unroll, num_envs), obs_dim, action_dim)
    update_inputs = _random_inputs(k_update, (config.num_minibatches, minibatch, config.seq_len), obs_dim, action_dim)
    _, compile_r, run_r, _ = time_compiled(rollout_filter, params, rollout_inputs)
    _, compile_u, run_u, _ = time_compiled(update_filter, params, update_inputs)
    layout = dict(
        num_envs=num_envs,
        unroll_length=unroll,
        seq_len=config.seq_len,
        minibatch_sequences=minibatch,
        num_minibatches=config.num_minibatches,
        update_epochs=config.update_epochs,
        obs_dim=obs_dim,
        action_dim=action_dim,
    )
    refiltered = config.update_epochs * config.steps_per_update
    row = functools.partial(make_row, kind="filter", env=env_label, num_envs=num_envs, obs_dim=obs_dim, config=layout)
    return [
        row("bi_filter_rollout", env_steps=unroll * num_envs, compile_s=compile_r, run_s=run_r),
        row("bi_filter_update", env_steps=refiltered, compile_s=compile_u, run_s=run_u),
    ]
