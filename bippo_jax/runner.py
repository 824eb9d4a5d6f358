"""The host loop of a command-line run: the jitted program in chunks, checkpoints, logs, failures.

The run is ``make_trainer``'s ``init`` followed by ``run(state, checkpoint_every)`` chunks
(vmapped over seeds), the same update step and random stream as one ``lax.scan`` over the
whole run; between chunks the host

  * checks the per-update health flags and metrics and stops at the first NaN/Inf, naming
    it and its update, without saving the bad state (the last good checkpoint stays);
  * rewrites ``metrics.csv``, appends TensorBoard events and saves a full checkpoint;

and a Ctrl-C at any point saves the last completed state and exits with status 130.
Progress lines come from the program itself (``jax.debug.callback`` after every update).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from bippo_jax import checkpoint, run_io
from bippo_jax.agent import Agent
from bippo_jax.config import RESUMABLE_KEYS, Config
from bippo_jax.train import FAILURE_ORDER, TrainState, make_trainer

INTERRUPTED = 130  # the shell's status for a process ended by SIGINT
FAILED = 1
HEARTBEAT_S = 30.0


class _Relay:
    """The progress callback compiled into the program; forwards to the current run's printer."""

    target: Callable[[dict[str, Any]], None] | None = None

    def __call__(self, metrics: dict[str, Any]) -> None:
        if self.target is not None:
            self.target(metrics)


@dataclasses.dataclass(frozen=True)
class Programs:
    """The jitted pieces of one config, vmapped over seeds: ``init(keys)`` and ``run(state, n)``."""

    init: Callable[[jax.Array], TrainState]
    run: Callable[[TrainState, int], tuple[TrainState, dict[str, jax.Array]]]
    relay: _Relay
    agent: Agent


def program_config(config: Config) -> Config:
    """The config with the host-only keys (and the seed, an argument) reset: runs that differ
    only there share one compiled program within a process (tests, resumed runs)."""
    host = {k: getattr(Config, k) for k in RESUMABLE_KEYS if k != "total_steps"}
    return dataclasses.replace(config, seed=0, **host)


@functools.lru_cache(maxsize=4)
def programs(config: Config) -> Programs:
    relay = _Relay()
    trainer = make_trainer(config, progress_fn=relay)
    run = jax.jit(lambda state, n: jax.vmap(lambda s: trainer.run(s, n))(state), static_argnums=1)
    return Programs(init=jax.jit(jax.vmap(trainer.init)), run=run, relay=relay, agent=trainer.agent)


def _wait(tree: Any) -> Any:
    """Blocks until every array of ``tree`` is computed, polling, so that Ctrl-C is seen now
    (a blocking wait inside XLA would hold it until the whole chunk is done)."""
    leaves = jax.tree.leaves(tree)
    while not all(x.is_ready() for x in leaves):
        time.sleep(0.05)
    return tree


def _in_background(fn: Callable[[], Any], heartbeat: str) -> Any:
    """Runs ``fn`` (a compilation) on a worker thread while printing ``heartbeat`` lines; the main
    thread stays interruptible."""
    result: dict[str, Any] = {}

    def work():
        try:
            result["value"] = fn()
        except BaseException as e:  # handed to the main thread
            result["error"] = e

    worker = threading.Thread(target=work, daemon=True)
    with run_io.Heartbeat(heartbeat, HEARTBEAT_S):
        worker.start()
        while worker.is_alive():
            worker.join(0.1)
    if "error" in result:
        raise result["error"]
    return result["value"]


def chunk_sizes(start: int, num_updates: int, every: int) -> list[int]:
    """Updates per chunk from ``start`` to ``num_updates``: ``every`` each (0 = all at once)."""
    remaining = num_updates - start
    every = every or max(remaining, 1)
    return [min(every, remaining - done) for done in range(0, remaining, every)]


def _score(config: Config, metrics: dict[str, np.ndarray]) -> float:
    """The checkpoint's score: the latest evaluation return, else training return (seed mean)."""
    name = "eval_return" if "eval_return" in metrics else "episode_return"
    return float(np.mean(metrics[name][:, -1])) if metrics[name].size else math.nan


def _nonfinite_leaf(tree: Any) -> str:
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if np.issubdtype(leaf.dtype, np.inexact) and not np.all(np.isfinite(np.asarray(leaf))):
            return jax.tree_util.keystr(path)
    return "?"


def _describe_failure(name: str, state: TrainState) -> str:
    if name == "params_finite":
        return f"the parameters (first non-finite leaf at the chunk's end: {_nonfinite_leaf(state.params)})"
    if name == "imputer_state_finite":
        return "the imputer state (BI-PPO's beliefs) carried by the rollout"
    return name


def _concat(history: dict[str, np.ndarray], metrics: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not history:
        return metrics
    return {k: np.concatenate([history[k], v], axis=1) for k, v in metrics.items()}


class _Run:
    """One command-line run's host state: its folder, outputs and last completed state."""

    def __init__(self, config: Config, run_dir: str, state: TrainState, history: dict[str, np.ndarray]):
        self.config, self.run_dir, self.state, self.history = config, run_dir, state, history
        self.saved_update = self.update  # a fresh run's initial state is reproduced from its seed

    @property
    def update(self) -> int:
        return next(iter(self.history.values())).shape[1] if self.history else 0

    def write_metrics(self) -> None:
        if self.history:
            rows = run_io.metrics_rows(self.history, self.config.num_seeds, self.config.seed)
            run_io.write_metrics_csv(os.path.join(self.run_dir, "metrics.csv"), rows)

    def save(self) -> str:
        path = checkpoint.save(
            self.run_dir,
            self.state,
            update=self.update,
            score=_score(self.config, self.history) if self.history else math.nan,
            config=self.config.to_dict(),
            metrics=self.history,
            keep=self.config.keep_checkpoints,
        )
        self.saved_update = self.update
        return path


def _last_good(run_dir: str) -> str:
    found = checkpoint.list_checkpoints(run_dir)
    return f"the last good checkpoint is {found[-1].path} (update {found[-1].update})" if found else "no checkpoint"


def train(config: Config, run_dir: str, resume: checkpoint.CheckpointInfo | None = None) -> int:
    """Trains ``config`` into ``run_dir`` (from checkpoint ``resume`` if given); returns the exit status."""
    program = programs(program_config(config))
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds)
    if resume is not None:
        state, history, _ = checkpoint.restore(resume.path, jax.eval_shape(program.init, keys))
        print(f"resuming from {resume.path} (update {resume.update})", flush=True)
    else:
        state, history = None, {}
    run = _Run(config, run_dir, state, history)
    sizes = chunk_sizes(run.update, config.num_updates, config.checkpoint_every)
    progress = run_io.Progress(config.num_updates, config.steps_per_update, config.log_every)
    board = None
    try:
        if config.tensorboard:
            board = run_io.TensorBoard(run_dir, purge_step=run.update * config.steps_per_update + 1)

        def compile_all():
            if run.state is None:
                run.state = program.init(keys)
            return {n: program.run.lower(run.state, n).compile() for n in set(sizes)}

        print(
            f"compiling the training program ({len(set(sizes))} chunk size(s) of {sorted(set(sizes))} updates; "
            "the first compile of an MJX task takes ~0.5-3 minutes on a CPU) ...",
            flush=True,
        )
        start = time.perf_counter()
        compiled = _in_background(compile_all, "still compiling")
        compile_s = time.perf_counter() - start
        print(f"compiled in {compile_s:.1f}s; training updates {run.update + 1}..{config.num_updates}", flush=True)

        program.relay.target = progress
        start = time.perf_counter()
        for n in sizes:
            new_state, metrics = _wait(compiled[n](run.state))
            metrics = {k: np.asarray(v) for k, v in metrics.items()}
            failure = run_io.first_failure(metrics, FAILURE_ORDER)
            first_update = run.update + 1
            run.history = _concat(run.history, metrics)
            run.write_metrics()
            if board is not None:
                board.write(metrics)
            if failure is not None:
                progress.flush()
                name, offset = failure
                update = first_update + offset - 1
                print(
                    f"error: training went numerically wrong: {_describe_failure(name, new_state)} is NaN/Inf "
                    f"first at update {update} (env step {update * config.steps_per_update:,}); "
                    f"{_last_good(run_dir)}; the failed state was not saved",
                    file=sys.stderr,
                )
                return FAILED
            run.state = new_state
            run.save()
        train_s = time.perf_counter() - start
        progress.flush()
        return _finish(run, compile_s, train_s, sum(sizes))
    except KeyboardInterrupt:
        program.relay.target = None
        progress.flush()
        if run.update > run.saved_update:
            run.save()
        print(
            f"\ninterrupted at update {run.update}; {_last_good(run_dir)}. "
            f"Resume with: python -m bippo_jax.train resume={run_dir}",
            file=sys.stderr,
        )
        return INTERRUPTED
    except (OSError, checkpoint.CheckpointError) as e:
        print(f"error: {e}; {_last_good(run_dir)}", file=sys.stderr)
        return FAILED
    finally:
        program.relay.target = None
        if board is not None:
            board.close()


def _finish(run: _Run, compile_s: float, train_s: float, trained_updates: int) -> int:
    """Final parameters, ``summary.json`` and the summary line (throughput of this session's updates)."""
    config, metrics = run.config, run.history
    run_io.write_params(
        os.path.join(run.run_dir, "params.msgpack"), {"params": run.state.params, "norm": run.state.norm}
    )
    total_steps = trained_updates * config.steps_per_update * config.num_seeds
    final = metrics["episode_return"][:, -1]
    summary = {
        "compile_s": round(compile_s, 2),
        "train_s": round(train_s, 2),
        "steps_per_s": round(total_steps / max(train_s, 1e-9), 1),
        "final_episode_return_per_seed": [round(float(x), 3) for x in final],
        "best_episode_return": round(run_io.best_episode_return(metrics), 3),
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
    }
    run_io.write_atomic(os.path.join(run.run_dir, "summary.json"), json.dumps(summary, indent=2))
    print(
        f"done: {total_steps:,} env steps in {train_s:.1f}s ({summary['steps_per_s']:,.0f} steps/s, "
        f"compile {compile_s:.1f}s); final episode return {np.mean(final):.2f} "
        f"(best {summary['best_episode_return']:.2f}); wrote {run.run_dir}",
        flush=True,
    )
    return 0
