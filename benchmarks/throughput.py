"""Env steps per second of BI-PPO against the env ceiling and Brax's PPO, measured in one process.

    python -m benchmarks.throughput --suite headline            # GPU: Ant, 4096 envs (see README.md)
    python -m benchmarks.throughput --suite all --tiny          # CPU, tiny sizes

Every number is wall time on one device after compilation; compile_s is trace + lower +
XLA compile of that program (``jax.jit(f).lower(args).compile()``). Rows:

- ``ceiling``: the vmapped Brax env (episode limit, auto-reset) stepping with uniform random
  actions in [−1, 1] under ``lax.scan``: ``--steps`` steps × num_envs per call.
- ``ceiling+corruption``: the same plus our observation corruption every step (the
  rollout's ``draw_observation``: MAR mask on x_{t−1}, a_{t−1} with η = 0.3, and σ = 1 noise).
- ``brax_ppo``: ``brax.training.agents.ppo.train`` with its published Ant settings at the
  same num_envs and env steps per update; steps/s from Brax's training wall time of the
  epochs after the first (no compilation, no evaluation), compile_s estimated from the
  first epoch (``benchmarks/brax_ppo.py``).
- ``ppo``, ``zero``, ``fa``, ``ei``, ``dr``, ``bi``: our ``make_train(config)`` train_fn
  (gpu preset at the same sample layout as Brax: steps per update, minibatches, 4 epochs;
  MAR η = 0.3, σ = 1 for every method; no evaluation), compiled ahead of time; one call =
  initialization + ``--updates`` updates; steps/s = their env steps / the call's wall time.
  With seeds > 1 the train_fn is vmapped over seeds and steps/s is the aggregate.
- ``bi_filter_rollout`` / ``bi_filter_update``: BI-PPO's imputer alone (transition network,
  learned b̃_1, masked Kalman update, log-likelihood, Σ features) on random inputs of the
  trainer's shapes: one rollout's filtering (num_envs × unroll_length steps, forward) and
  one update's re-filtering (update_epochs × num_minibatches gradients of the model loss
  over the trainer's minibatch of sequences). Steps/s = filtered steps / s.
- BI's ``filter_share`` = (filter rollout time + filter update time) / BI's time per update;
  ``filter_share_vs_ref`` = 1 − steps/s(bi) / steps/s(ref), ref = ``zero`` if measured
  (the same trainer and networks without the belief), else the oracle ``ppo``.

ratio_to_ceiling divides by the clean ceiling at the same env and total env count;
ratio_to_brax by Brax PPO at the same env and num_envs (single-seed rows only). Each suite
writes ``<out>/<suite>-<device>-<date>.json`` (rewritten after every row, so a run cut
short keeps what it measured) and a PNG; the markdown tables are printed last.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import functools
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# bippo_jax before any JAX computation: its import sizes XLA's CPU thread pool.
import bippo_jax  # noqa: F401  (import order)
from benchmarks import brax_ppo, report
from bippo_jax.config import METHOD_NAMES, Config, make_config
from bippo_jax.corruption import init_mar_coefficients
from bippo_jax.envs import default_backend, make_env
from bippo_jax.methods import StepInput
from bippo_jax.networks import ActorCritic
from bippo_jax.rollout import Corruption, draw_observation
from bippo_jax.train import make_agent, make_train

SUITES = ("headline", "envs", "dims", "seeds")
DEFAULT_METHODS = "ppo,fa,ei,dr,bi"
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


def time_compiled(fn: Callable, *args, min_seconds: float = 1.0, max_calls: int = 3) -> tuple[Any, float, float]:
    """(output, compile seconds, median seconds per call of the compiled program).

    Calls again while the calls so far took less than ``min_seconds`` in all (short
    programs are timed over up to ``max_calls`` calls; long ones once).
    """
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    durations: list[float] = []
    while not durations or (sum(durations) < min_seconds and len(durations) < max_calls):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        durations.append(time.perf_counter() - start)
    return out, compile_s, statistics.median(durations)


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
    """(D, A) of a task. Brax's ``observation_size`` runs an eager reset (~40 s on the CPU the
    first time in a process), so ask once per task."""
    env = make_env(env_name, default_backend(env_name), episode_length)
    return env.observation_size, env.action_size


def trainer_config(sizes: Sizes, method: str, env: str, num_envs: int) -> Config:
    """The gpu preset at the benchmark's sample layout (Brax's), for ``updates`` updates."""
    if sizes.steps_per_update % num_envs:
        raise ValueError(f"steps per update {sizes.steps_per_update} do not split over {num_envs} envs")
    unroll = sizes.steps_per_update // num_envs
    seq_len = max(d for d in range(1, min(sizes.seq_len, unroll) + 1) if unroll % d == 0)
    return make_config(
        dict(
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
            num_minibatches=sizes.num_minibatches,
            total_steps=sizes.updates * sizes.steps_per_update,
            eval_every=0,
        )
    )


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
                obs, _ = draw_observation(k_obs, state.obs, obs, action, setting)
            return (state, obs), None

        init = (state, jnp.zeros((num_envs, obs_dim)))
        (state, obs), _ = jax.lax.scan(step, init, jax.random.split(k_steps, sizes.steps))
        return jnp.sum(state.obs) + jnp.sum(obs)

    _, compile_s, run_s = time_compiled(run, jax.random.PRNGKey(0))
    name = "ceiling+corruption" if corrupt else "ceiling"
    return make_row(name, "ceiling", env_name, num_envs, obs_dim, sizes.steps * num_envs, compile_s, run_s)


def measure_trainer(sizes: Sizes, method: str, env_name: str, num_envs: int, num_seeds: int = 1) -> dict:
    config = trainer_config(sizes, method, env_name, num_envs)
    start = time.perf_counter()
    train_fn = make_train(config)  # host set-up: the env, the sizes; nothing compiles yet
    make_s = time.perf_counter() - start
    key = jax.random.PRNGKey(config.seed)
    fn, arg = (train_fn, key) if num_seeds == 1 else (jax.vmap(train_fn), jax.random.split(key, num_seeds))
    (_, metrics), compile_s, run_s = time_compiled(fn, arg, max_calls=1)
    finite = bool(all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values()))
    steps = num_seeds * config.num_updates * config.steps_per_update
    obs_dim, _ = env_dims(env_name, config.episode_length)
    return make_row(
        method, "trainer", env_name, num_envs, obs_dim, steps, compile_s, run_s, num_seeds, finite=finite,
        make_train_s=make_s, config=config.to_dict(),
    )  # fmt: skip


def measure_brax(sizes: Sizes, env_name: str, num_envs: int) -> dict | None:
    rollouts = sizes.brax_batch_size * sizes.num_minibatches
    if rollouts % num_envs or sizes.steps_per_update % rollouts:
        print(f"  brax_ppo skipped: its {rollouts} rollouts per update do not fit {num_envs} envs / the layout")
        return None
    settings = {
        **brax_ppo.PUBLISHED_ANT,
        "num_envs": num_envs,
        "batch_size": sizes.brax_batch_size,
        "num_minibatches": sizes.num_minibatches,
        "unroll_length": sizes.steps_per_update // rollouts,
        "episode_length": sizes.episode_length,
        # Epochs of `updates` training steps: the warm-up ones compile, the last is measured.
        "num_timesteps": (brax_ppo.WARMUP_EPOCHS + 1) * sizes.updates * sizes.steps_per_update,
        "num_evals": brax_ppo.WARMUP_EPOCHS + 2,
    }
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

        def unroll_one(state, sequence):
            return jax.lax.scan(lambda s, i: imputer_step(p, s, i), state, sequence)

        _, imputation = jax.vmap(unroll_one)(starts(p, minibatch), inputs)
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
    _, compile_r, run_r = time_compiled(rollout_filter, params, rollout_inputs)
    _, compile_u, run_u = time_compiled(update_filter, params, update_inputs)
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


class Bench:
    """Measures rows once per process (later suites reuse them) within an optional time budget."""

    def __init__(self, sizes: Sizes, methods: list[str], brax: bool, time_budget: float | None):
        self.sizes, self.methods, self.brax, self.time_budget = sizes, methods, brax, time_budget
        self.memo: dict[tuple, list[dict]] = {}
        self.start = time.perf_counter()
        self.rows: list[dict] = []  # the running suite's rows, in order
        self.errors: list[str] = []
        self.on_rows: Callable[[], None] | None = None  # called whenever rows change

    def begin(self, on_rows: Callable[[], None]) -> None:
        self.rows, self.on_rows = [], on_rows

    def _get(self, key: tuple, measure: Callable[[], dict | list[dict] | None]) -> list[dict]:
        if key not in self.memo:
            self.memo[key] = self._measure(key, measure)
        self.rows += self.memo[key]
        if self.on_rows is not None:
            self.on_rows()
        return self.memo[key]

    def _measure(self, key: tuple, measure: Callable[[], dict | list[dict] | None]) -> list[dict]:
        elapsed = time.perf_counter() - self.start
        if self.time_budget is not None and elapsed > self.time_budget:
            print(f"[{elapsed:7.1f}s] skipped {key}: past the --time-budget of {self.time_budget:.0f} s", flush=True)
            self.errors.append(f"{key}: skipped, past the time budget")
            return []
        print(f"[{elapsed:7.1f}s] measuring {key}", flush=True)
        try:
            out = measure()
        except Exception as e:  # keep the other rows
            print(f"  FAILED {key}: {type(e).__name__}: {e}", flush=True)
            self.errors.append(f"{key}: {type(e).__name__}: {e}")
            out = None
        rows = [] if out is None else out if isinstance(out, list) else [out]
        for r in rows:
            print(f"  {r['name']}: {r['steps_per_s']:,.0f} steps/s, compile {r['compile_s']:.1f} s", flush=True)
        return rows

    def ceilings(self, env: str, num_envs: int) -> list[dict]:
        return self.ceiling(env, num_envs) + self._get(
            ("ceiling+corruption", env, num_envs), lambda: measure_ceiling(self.sizes, env, num_envs, True)
        )

    def ceiling(self, env: str, num_envs: int) -> list[dict]:
        return self._get(("ceiling", env, num_envs), lambda: measure_ceiling(self.sizes, env, num_envs, False))

    def trainer(self, method: str, env: str, num_envs: int, num_seeds: int = 1) -> list[dict]:
        key = ("trainer", method, env, num_envs, num_seeds)
        return self._get(key, lambda: measure_trainer(self.sizes, method, env, num_envs, num_seeds))

    def brax_ppo(self, env: str, num_envs: int) -> list[dict]:
        if not self.brax:
            return []
        return self._get(("brax_ppo", env, num_envs), lambda: measure_brax(self.sizes, env, num_envs))

    def bi_filter(self, env: str, num_envs: int, obs_dim: int | None = None) -> list[dict]:
        def measure():
            config = trainer_config(self.sizes, "bi", env, num_envs)
            task_dim, action_dim = env_dims(env, config.episode_length)
            label = env if obs_dim is None else "synthetic"
            return measure_filter(config, obs_dim or task_dim, action_dim, label)

        return self._get(("bi_filter", env, num_envs, obs_dim), measure)

    def lookup(self, kind: str, **match) -> dict | None:
        for rows in self.memo.values():
            for r in rows:
                if r["name"] == kind and all(r[k] == v for k, v in match.items()):
                    return r
        return None

    # ---- suites: each measures (or reuses) its rows into self.rows ------------------
    def headline(self) -> None:
        env, n = self.sizes.env, self.sizes.num_envs
        self.ceilings(env, n)
        self.brax_ppo(env, n)
        for method in self.methods:
            self.trainer(method, env, n)
            if method == "bi":
                self.bi_filter(env, n)

    def envs(self) -> None:
        for n in self.sizes.num_envs_list:
            self.ceiling(self.sizes.env, n)
            for method in ("ppo", "bi"):
                self.trainer(method, self.sizes.env, n)

    def dims(self) -> None:
        n = self.sizes.dims_num_envs
        for dim in self.sizes.filter_dims:  # first: cheap, and the clearest view of the O(D³) cost
            self.bi_filter(self.sizes.env, n, dim)
        for task in self.sizes.tasks:
            self.ceiling(task, n)
            for method in ("ppo", "bi"):
                self.trainer(method, task, n)

    def seeds(self) -> None:
        n = self.sizes.seeds_num_envs
        for s in self.sizes.seeds:
            self.ceiling(self.sizes.env, n * s)
            self.trainer("bi", self.sizes.env, n, s)

    def with_ratios(self, rows: list[dict]) -> list[dict]:
        """Copies of ``rows`` with ratios and BI's filter shares, from rows of this process."""
        out = []
        for r in rows:
            r = dict(r)
            if r["kind"] != "filter":
                ceiling = self.lookup("ceiling", env=r["env"], num_envs=r["num_envs"] * r["num_seeds"])
                brax = self.lookup("brax_ppo", env=r["env"], num_envs=r["num_envs"])
                r["ratio_to_ceiling"] = r["steps_per_s"] / ceiling["steps_per_s"] if ceiling else None
                r["ratio_to_brax"] = r["steps_per_s"] / brax["steps_per_s"] if brax and r["num_seeds"] == 1 else None
            if r["name"] == "bi" and r["num_seeds"] == 1:
                r.update(self._filter_share(r))
            out.append(r)
        return out

    def _filter_share(self, bi: dict) -> dict:
        share = {}
        match = dict(env=bi["env"], num_envs=bi["num_envs"], obs_dim=bi["obs_dim"])
        rollout, update = self.lookup("bi_filter_rollout", **match), self.lookup("bi_filter_update", **match)
        if rollout and update:
            per_update_s = bi["config"]["num_envs"] * bi["config"]["unroll_length"] / bi["steps_per_s"]
            share["filter_share"] = (rollout["run_s"] + update["run_s"]) / per_update_s
        for ref_name in ("zero", "ppo"):
            ref = self.lookup(ref_name, env=bi["env"], num_envs=bi["num_envs"], num_seeds=1)
            if ref:
                share["filter_share_vs_ref"] = 1.0 - bi["steps_per_s"] / ref["steps_per_s"]
                share["filter_share_ref"] = ref_name
                break
        return share


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, Sizes]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="headline", help=f"comma-separated: {', '.join(SUITES)}, or all")
    parser.add_argument("--tiny", action="store_true", help="CPU test sizes (inverted_pendulum, 16 envs, ...)")
    parser.add_argument("--methods", default=DEFAULT_METHODS, help="our methods in the headline suite")
    parser.add_argument("--no-brax", action="store_true", help="skip Brax's PPO (the headline's reference row)")
    parser.add_argument("--env", help="task of the headline, envs and seeds suites")
    parser.add_argument("--num-envs", type=int, help="envs of the headline suite")
    parser.add_argument("--num-envs-list", help="envs suite: comma-separated env counts")
    parser.add_argument("--tasks", help="dims suite: comma-separated tasks")
    parser.add_argument("--dims-num-envs", type=int, help="dims suite: envs per task")
    parser.add_argument("--filter-dims", help="dims suite: comma-separated D for the filter alone")
    parser.add_argument("--seeds", help="seeds suite: comma-separated seed counts")
    parser.add_argument("--seeds-num-envs", type=int, help="seeds suite: envs per seed")
    parser.add_argument("--steps", type=int, help="ceiling: steps per env per measured call")
    parser.add_argument("--updates", type=int, help="our trainer: updates per measured call (Brax: per epoch)")
    parser.add_argument("--steps-per-update", type=int, help="env steps per update, ours and Brax's")
    parser.add_argument("--num-minibatches", type=int, help="minibatches per epoch, ours and Brax's")
    parser.add_argument("--brax-batch-size", type=int, help="Brax's batch_size (its unroll = steps/(batch·mb))")
    parser.add_argument("--time-budget", type=float, help="seconds after which no new measurement starts")
    parser.add_argument("--compile-cache", action="store_true", help="allow JAX's persistent compilation cache")
    parser.add_argument("--out", default="benchmarks/results", help="folder for the JSON and PNG files")
    args = parser.parse_args(argv)
    suites = list(SUITES) if args.suite == "all" else args.suite.split(",")
    for suite in suites:
        if suite not in SUITES:
            parser.error(f"--suite {suite!r} is unknown; allowed: {', '.join(SUITES)}, all")
    args.suites = suites

    def ints(text):
        return tuple(int(x) for x in text.split(","))

    changes = dict(
        env=args.env,
        num_envs=args.num_envs,
        num_envs_list=args.num_envs_list and ints(args.num_envs_list),
        tasks=args.tasks and tuple(args.tasks.split(",")),
        dims_num_envs=args.dims_num_envs,
        filter_dims=args.filter_dims and ints(args.filter_dims),
        seeds=args.seeds and ints(args.seeds),
        seeds_num_envs=args.seeds_num_envs,
        steps=args.steps,
        updates=args.updates,
        steps_per_update=args.steps_per_update,
        num_minibatches=args.num_minibatches,
        brax_batch_size=args.brax_batch_size,
    )
    sizes = dataclasses.replace(
        TINY_SIZES if args.tiny else GPU_SIZES, **{k: v for k, v in changes.items() if v is not None}
    )
    return args, sizes


def main(argv: list[str] | None = None) -> int:
    args, sizes = parse_args(argv)
    if not args.compile_cache:
        # compile_s must measure compilation, not a hit from an earlier run: a cache of this
        # process only (it still serves Brax's second, identical compile: brax_ppo.py).
        cache_dir = tempfile.mkdtemp(prefix="throughput-jax-cache-")
        atexit.register(shutil.rmtree, cache_dir, ignore_errors=True)
        jax.config.update("jax_compilation_cache_dir", cache_dir)
    methods = []
    for method in args.methods.split(","):
        if method in METHOD_NAMES:
            methods.append(method)
        else:
            print(f"skipping method {method!r}: not in bippo_jax.config.METHOD_NAMES {METHOD_NAMES}")
    bench = Bench(sizes, methods, not args.no_brax, args.time_budget)
    config = {**dataclasses.asdict(sizes), "methods": methods, "brax": bench.brax, "eta": ETA, "sigma": SIGMA}
    meta = report.metadata(config)
    os.makedirs(args.out, exist_ok=True)
    tables = []
    for suite in args.suites:
        json_path = report.result_path(args.out, suite, meta, "json")

        def write(suite=suite, json_path=json_path):
            report.write_json(json_path, meta, suite, bench.with_ratios(bench.rows), bench.errors)

        bench.begin(write)
        getattr(bench, suite)()
        write()
        rows = bench.with_ratios(bench.rows)
        if rows:
            report.plot(suite, meta, rows, json_path[: -len(".json")] + ".png")
        print(f"wrote {json_path}", flush=True)
        tables.append(report.markdown_table(suite, meta, rows))
    print("\n" + "\n\n".join(tables), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
