"""How long one sweep program would take on this device, timed from its parts, before the grid runs.

    python -m experiments.sweep_probe --task hopper --method bi --seeds 1,3   # GPU: the sweep's gpu layout
    python -m experiments.sweep_probe --tiny                                 # CPU check (~1 minute)

A sweep program (``experiments.sweep``: ``make_protocol`` vmapped over one task's grid of
(η, σ, seed)) runs thousands of sequential steps: on a GPU at 256 envs per run its wall time
is set by their latency, not by the device's throughput (``README.md``, the failed H200
call). This probe builds the same grid and config, compiles the program's three parts as
separate jitted programs vmapped over that grid, times each once compiled, and predicts the
whole program's wall time from them:

    T ≈ (U / K) · t_train + E · t_eval,full + t_execute,full

- ``t_train``: ``K`` updates of the trainer (``--updates``, default the layout's
  ``eval_every``, the protocol's chunk); ``U`` = updates per run.
- ``t_eval``: one periodic evaluation (``num_eval_envs`` episodes, stochastic or not as the
  config says), ``E`` = the protocol's evaluations (one per chunk).
- ``t_execute``: the best parameters' final ``--episodes`` deterministic episodes.

Evaluations stop once every episode has ended, and a barely trained policy falls early (a
hopper in tens of steps), so the measured times are scaled to ``episode_length`` steps:
``t_full = t · episode_length / steps_run``, the bound for a policy that survives every
episode. The parts are timed after ``K`` updates of training, not at the program's end.
One process per call; ``--seeds 1,3`` probes both grid sizes in turn (does a larger grid
cost more wall time?). Prints a table last and writes ``--out`` as JSON with the run header.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

from experiments.sweep import (
    LAYOUTS,
    TASKS,
    backend_overrides,
    grid_inputs,
    on_backend,
    parse_list,
    program_overrides,
    settings_for,
)


def _timed(fn, *args) -> tuple[Any, float, float]:
    """(result, compile s, run s) of ``jax.jit(fn)`` on ``args``: compiled ahead, then one call."""
    import jax

    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, compile_s, time.perf_counter() - start


def probe(overrides: dict, settings: list[tuple[float, float]], num_seeds: int, updates: int, episodes: int) -> dict:
    """Times the three parts of one sweep program over its grid; see the module docstring."""
    import jax
    import numpy as np

    from bippo_jax.config import make_config
    from bippo_jax.evaluate import execute
    from bippo_jax.rollout import run_episodes
    from bippo_jax.train import make_trainer

    config = make_config(overrides)
    # The protocol's trainer: no evaluations of its own (they are timed apart, below).
    trainer = make_trainer(dataclasses.replace(config, eval_every=0))
    env, agent = trainer.env, trainer.agent
    grid, (keys, etas, sigmas) = grid_inputs(config.seed, settings, num_seeds)

    state, init_compile_s, _ = _timed(jax.vmap(trainer.init), keys, etas, sigmas)
    state, train_compile_s, train_s = _timed(jax.vmap(lambda s: trainer.run(s, updates)[0]), state)

    def evaluation(s, key):
        return run_episodes(
            env,
            agent,
            s.params,
            s.norm,
            s.setting,
            key,
            config.num_eval_envs,
            config.episode_length,
            config.deterministic_eval,
        )

    def final(s, key):
        return execute(env, agent, s.params, s.norm, s.setting, key, episodes, config.episode_length)

    eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)
    evals, eval_compile_s, eval_s = _timed(jax.vmap(evaluation), state, eval_keys)
    runs, execute_compile_s, execute_s = _timed(jax.vmap(final), state, eval_keys)

    # The while loop of a vmapped evaluation runs until its longest episode has ended.
    eval_steps = max(int(np.max(np.asarray(evals.length))), 1)
    execute_steps = max(int(np.max(np.asarray(runs.length))), 1)
    scale = lambda t, steps: t * config.episode_length / steps  # noqa: E731
    num_evals = -(-config.num_updates // config.eval_every)
    train_total = config.num_updates / updates * train_s
    eval_total = num_evals * scale(eval_s, eval_steps)
    execute_total = scale(execute_s, execute_steps)
    total = train_total + eval_total + execute_total
    return dict(
        task=config.env,
        method=config.method,
        num_runs=len(grid),
        num_seeds=num_seeds,
        num_envs=config.num_envs,
        updates_timed=updates,
        num_updates=config.num_updates,
        num_evals=num_evals,
        steps_per_run=config.num_updates * config.steps_per_update,
        compile_s=dict(init=init_compile_s, train=train_compile_s, evaluate=eval_compile_s, execute=execute_compile_s),
        train_s=train_s,
        train_s_per_update=train_s / updates,
        eval_s=eval_s,
        eval_steps=eval_steps,
        execute_s=execute_s,
        execute_steps=execute_steps,
        predicted_s=dict(
            train=train_total,
            evaluate=eval_total,
            execute=execute_total,
            total=total,
        ),
        config=config.to_dict(),
    )


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="hopper", help=f"one of {', '.join(TASKS)}")
    parser.add_argument("--method", default="bi")
    parser.add_argument("--seeds", default="1,3", help="comma-separated seed counts, probed in turn")
    parser.add_argument("--etas", default="0,0.1,0.2,0.3")
    parser.add_argument("--sigmas", default="0.1,1")
    parser.add_argument("--steps", type=int, default=None, help="env steps per run (default: the layout's)")
    parser.add_argument("--updates", type=int, default=None, help="updates timed (default: the layout's eval_every)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes of the final execution")
    parser.add_argument("--layout", choices=sorted(LAYOUTS), default="paper")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    parser.add_argument("--tiny", action="store_true", help="--layout tiny --task inverted_pendulum --seeds 1")
    parser.add_argument("--out", help="write the results here as JSON")
    args = parser.parse_args(argv)
    if args.tiny:
        args.layout, args.task, args.seeds = "tiny", "inverted_pendulum", "1"
    if args.task not in TASKS:
        parser.error(f"--task {args.task!r}: not one of the paper's tasks {', '.join(TASKS)}")
    try:
        args.seed_counts = parse_list(args.seeds, int)
        args.eta_list, args.sigma_list = parse_list(args.etas), parse_list(args.sigmas)
    except ValueError as e:
        parser.error(f"--seeds/--etas/--sigmas: {e}")
    if not args.seed_counts or min(args.seed_counts) <= 0:
        parser.error(f"--seeds {args.seeds!r}: give positive seed counts")
    if args.episodes <= 0 or (args.updates is not None and args.updates <= 0):
        parser.error("--episodes and --updates must be positive")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    import jax

    from bippo_jax.config import ConfigError, make_config, parse_overrides

    settings = settings_for(args.method, args.eta_list, args.sigma_list, clean=True)
    try:  # every bad key or size is named here, before compiling
        overrides = program_overrides(args.layout, args.task, args.method, args.steps, parse_overrides(args.set))
        overrides = on_backend(overrides, backend_overrides(args.layout, overrides), jax.default_backend())
        config = make_config(overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    updates = args.updates or config.eval_every
    from benchmarks.report import run_header

    command = " ".join(["python -m experiments.sweep_probe", *argv])
    results = {**run_header(), "command": command, "layout": args.layout, "probes": []}
    for seeds in args.seed_counts:
        result = probe(overrides, settings, seeds, updates, args.episodes)
        results["probes"].append(result)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(results, f, indent=2)
        print(f"[{args.task} {args.method}, {result['num_runs']} runs] done", flush=True)

    print(f"\n{results['device']}, jax {results['jax']}, layout {args.layout}, {args.task} {args.method}")
    print(
        f"{'runs':>5}{'s/update':>10}{'eval s':>8}{'(steps)':>8}{'exec s':>8}{'(steps)':>8}"
        f"{'pred. train':>12}{'pred. eval':>11}{'pred. exec':>11}{'pred. total':>12}{'compile':>9}"
    )
    for r in results["probes"]:
        p = r["predicted_s"]
        print(
            f"{r['num_runs']:>5}{r['train_s_per_update']:>10.3f}{r['eval_s']:>8.2f}{r['eval_steps']:>8}"
            f"{r['execute_s']:>8.2f}{r['execute_steps']:>8}{p['train']:>12.0f}{p['evaluate']:>11.0f}"
            f"{p['execute']:>11.0f}{p['total']:>12.0f}{sum(r['compile_s'].values()):>9.0f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
