"""The host loop of a command-line run: the jitted program in chunks, checkpoints, logs, failures.

The run is ``make_trainer``'s ``init`` followed by ``run(state, checkpoint_every)`` chunks
(vmapped over seeds), the same update step and random stream as one ``lax.scan`` over the
whole run; between chunks the host

  * checks the per-update health flags and metrics and stops at the first NaN/Inf, naming
    it and its update, without saving the bad state (the last good checkpoint stays);
  * rewrites ``metrics.csv``, appends TensorBoard events and saves a full checkpoint;

and a Ctrl-C (SIGINT) or a SIGTERM (what schedulers send before they kill) at any point
finishes the chunk in flight, saves it and exits with status 130 or 143; a second one exits
at once, with the last saved checkpoint intact (a checkpoint is written into a temporary
folder and renamed: a kill mid-save leaves the previous one as it was).
Progress lines come from the program itself (``jax.debug.callback`` after every update).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import checkpoint, run_io
from bippo_jax.agent import Agent
from bippo_jax.config import RESUMABLE_KEYS, Config
from bippo_jax.parallel import resolve_num_devices
from bippo_jax.train import FAILURE_ORDER, TrainState, make_trainer

INTERRUPTED = 130  # the shell's status for a process ended by SIGINT
TERMINATED = 143  # ... and by SIGTERM
FAILED = 1
HEARTBEAT_S = 30.0


class Terminated(KeyboardInterrupt):
    """A SIGTERM, taken as a Ctrl-C is: finish the chunk, save, exit (status 143)."""


def _raise_terminated(signum, frame):
    raise Terminated


class _on_sigterm:
    """Within the block, SIGTERM raises ``Terminated`` in the main thread (elsewhere: no change)."""

    def __enter__(self):
        self.previous = None
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGTERM, _raise_terminated)
        return self

    def __exit__(self, *exc):
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)


class _signals_held:
    """Within the block SIGINT and SIGTERM are held, not raised: a checkpoint being written
    (orbax's threads, tensorstore) is finished, then the first held signal is raised as a
    Ctrl-C or ``Terminated``. An interrupt inside orbax surfaces as one of its own errors
    and would turn an orderly stop into a failed save. Main thread only (elsewhere: no change)."""

    def __enter__(self):
        self.held: int | None = None
        self.previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self.previous[signum] = signal.signal(signum, self._hold)
        return self

    def _hold(self, signum, frame):
        self.held = self.held or signum

    def __exit__(self, exc_type, exc, tb):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
        if self.held is not None and exc_type is None:
            raise Terminated if self.held == signal.SIGTERM else KeyboardInterrupt
        return False


class _Relay:
    """The progress callback compiled into the program; forwards to the current run's printer."""

    target: Callable[[dict[str, Any]], None] | None = None

    def __call__(self, metrics: dict[str, Any]) -> None:
        if self.target is not None:
            self.target(metrics)


@dataclasses.dataclass(frozen=True)
class Programs:
    """The jitted pieces of one config, vmapped over seeds: ``init(keys)`` and
    ``run(state, n, first_update, num_active=None)``."""

    init: Callable[[jax.Array], TrainState]
    run: Callable[..., tuple[TrainState, dict[str, jax.Array]]]  # (state, n, first_update, num_active=None)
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
    # ``first`` (the update the chunk starts after) and ``num_active`` (the updates it runs, of
    # its n slots) are shared by the seeds: unbatched, so the evaluation's and the slots' conds
    # are not turned into selects that run every branch.
    run = jax.jit(
        lambda state, n, first, num_active=None: jax.vmap(lambda s: trainer.run(s, n, first, num_active))(state),
        static_argnums=1,
    )
    return Programs(init=jax.jit(jax.vmap(trainer.init)), run=run, relay=relay, agent=trainer.agent)


class _Worker:
    """Runs ``fn`` (a compilation, or a chunk until its results are computed) on a daemon thread.

    ``wait()`` blocks in short joins, so a Ctrl-C reaches the main thread at once and the
    result is not lost: a call into XLA on the main thread would hold the interrupt until it
    returned (on the CPU a chunk's call returns only when the chunk is done) and then raise
    it in place of the result.
    """

    def __init__(self, fn: Callable[[], Any]):
        self._result: dict[str, Any] = {}
        self.done = threading.Event()  # (an interrupted Thread.join can report a live thread dead)
        threading.Thread(target=self._work, args=(fn,), daemon=True).start()

    def _work(self, fn: Callable[[], Any]) -> None:
        try:
            self._result["value"] = fn()
        except BaseException as e:  # handed to the main thread by wait()
            self._result["error"] = e
        finally:
            self.done.set()

    def wait(self) -> Any:
        while not self.done.wait(0.1):
            pass
        if "error" in self._result:
            raise self._result["error"]
        return self._result["value"]


def _compute(program: Callable[..., Any], *args: Any) -> Any:
    """One chunk, returned once its results are computed (not merely dispatched)."""
    return jax.block_until_ready(program(*args))


def chunk_sizes(start: int, num_updates: int, every: int) -> list[int]:
    """Updates per chunk from ``start`` to ``num_updates``: ``every`` each (0 = all at once)."""
    remaining = num_updates - start
    every = every or max(remaining, 1)
    return [min(every, remaining - done) for done in range(0, remaining, every)]


def _score(metrics: dict[str, np.ndarray]) -> float:
    """The checkpoint's score: the latest evaluation return, else training return (seed mean)."""
    name = "eval_return" if "eval_return" in metrics else "episode_return"
    return float(np.mean(metrics[name][:, -1]))


def _nonfinite_leaf(tree: Any) -> str:
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if np.issubdtype(leaf.dtype, np.inexact) and not np.all(np.isfinite(np.asarray(leaf))):
            return jax.tree_util.keystr(path)
    return "?"


# metric: (what happened, how the fraction reads, what it means for the run)
_WARNINGS = {
    "skipped_steps": (
        "a NaN/Inf gradient was skipped",  # update.finite_step
        "largest fraction of an update's steps skipped",
        "the parameters stayed finite",
    ),
    "belief_fallbacks": (
        "a non-finite belief was replaced",  # belief.finite_or
        "largest fraction of an update's rollout steps",
        "the run goes on, but its filter failed",
    ),
}


def _warn_nonfinite(name: str, flags: np.ndarray | None, first: int, progress) -> None:
    """A line on stderr when some of a chunk's updates had ``name`` > 0 (``_WARNINGS``):
    training goes on, but a run that does so often is not learning what its metrics suggest."""
    if flags is None or not np.any(flags > 0):
        return
    what, fraction, meaning = _WARNINGS[name]
    progress.flush()
    updates = np.flatnonzero(np.any(flags > 0, axis=0)) + first
    print(
        f"warning: {what} in {len(updates)} update(s) from update {updates[0]} "
        f"({fraction}: {float(np.max(flags)):.3g}); {meaning} (metric {name})",
        file=sys.stderr,
    )


def _describe_failure(name: str, state: TrainState) -> str:
    if name == "params_finite":
        return f"the parameters (first non-finite leaf at the chunk's end: {_nonfinite_leaf(state.params)})"
    if name == "imputer_state_finite":
        return "the imputer state (BI-PPO's beliefs) carried by the rollout"
    return name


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
            score=_score(self.history),
            config=self.config.to_dict(),
            metrics=self.history,
            keep=self.config.keep_checkpoints,
            devices=resolve_num_devices(self.config.num_devices, self.config.num_envs),
        )
        self.saved_update = self.update
        return path


def _last_good(run_dir: str) -> str:
    found = checkpoint.list_checkpoints(run_dir)
    return f"the last good checkpoint is {found[-1].path} (update {found[-1].update})" if found else "no checkpoint"


def _wait_or_finish(chunk: _Worker, first: int, last: int) -> tuple[Any, KeyboardInterrupt | None]:
    """Waits for a chunk; on the first Ctrl-C or SIGTERM, finishes it anyway so that it can be saved.

    Returns (result, the interrupt or None). A second one propagates (nothing more is saved).
    """
    try:
        return chunk.wait(), None
    except KeyboardInterrupt as stop:
        print(
            f"\ninterrupted: finishing updates {first}..{last} (in flight) to save them; Ctrl-C again to stop now",
            file=sys.stderr,
            flush=True,
        )
        return chunk.wait(), stop


def train(config: Config, run_dir: str, resume: checkpoint.CheckpointInfo | None = None) -> int:
    """Trains ``config`` into ``run_dir`` (from checkpoint ``resume`` if given); returns the exit status."""
    with _on_sigterm():
        return _train(config, run_dir, resume)


def _train(config: Config, run_dir: str, resume: checkpoint.CheckpointInfo | None) -> int:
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
    boards: list = []  # TensorBoard, W&B: each gets every chunk's metrics
    busy: _Worker | None = None  # the compilation or chunk running on a worker thread
    try:
        if not sizes:
            print(f"the run is already complete at update {run.update}", flush=True)
            return _finish(run, 0.0, 0.0, 0)
        if config.tensorboard:
            boards.append(run_io.TensorBoard(run_dir, purge_step=run.update * config.steps_per_update + 1))
        if config.wandb:
            boards.append(run_io.WandB(run_dir, config.wandb, config.to_dict()))

        # A last, shorter chunk runs in the same program as the others, in its first slots: one
        # compile of the update instead of two. Chunks that are all alike pass no num_active.
        slots, ragged = max(sizes), len(set(sizes)) > 1

        def num_active(n: int) -> tuple[jax.Array, ...]:
            return (jnp.int32(n),) if ragged else ()

        def compile_all():
            if run.state is None:
                run.state = program.init(keys)
            first = jnp.int32(run.update)
            return program.run.lower(run.state, slots, first, *num_active(slots)).compile()

        print(
            f"compiling the training program (chunks of {'/'.join(map(str, sorted(set(sizes))))} updates; "
            "an MJX task's first compile takes ~0.5-3 minutes on a CPU) ...",
            flush=True,
        )
        start = time.perf_counter()
        with run_io.Heartbeat("still compiling", HEARTBEAT_S):
            busy = _Worker(compile_all)
            compiled = busy.wait()
        compile_s = time.perf_counter() - start
        print(f"compiled in {compile_s:.1f}s; training updates {run.update + 1}..{config.num_updates}", flush=True)

        program.relay.target = progress
        start = time.perf_counter()
        for n in sizes:
            first = run.update + 1
            busy = _Worker(functools.partial(_compute, compiled, run.state, jnp.int32(run.update), *num_active(n)))
            (new_state, metrics), interrupted = _wait_or_finish(busy, first, first + n - 1)
            metrics = {k: np.asarray(v)[:, :n] for k, v in metrics.items()}  # [seeds, n]: the slots run
            run.history = run_io.extend_history(run.history, metrics)
            run.write_metrics()
            for board in boards:
                board.write(metrics)
            failure = run_io.first_failure(metrics, FAILURE_ORDER)
            if failure is not None:
                progress.flush()
                name, offset = failure
                update = first + offset - 1
                print(
                    f"error: training went numerically wrong: {_describe_failure(name, new_state)} is NaN/Inf "
                    f"first at update {update} (env step {update * config.steps_per_update:,}); "
                    f"{_last_good(run_dir)}; the failed state was not saved",
                    file=sys.stderr,
                )
                return FAILED
            for name in _WARNINGS:
                _warn_nonfinite(name, metrics.get(name), first, progress)
            run.state = new_state
            with _signals_held():
                run.save()
            if interrupted:
                raise interrupted
        train_s = time.perf_counter() - start
        progress.flush()
        return _finish(run, compile_s, train_s, sum(sizes))
    except KeyboardInterrupt as stop:
        status = TERMINATED if isinstance(stop, Terminated) else INTERRUPTED
        program.relay.target = None
        progress.flush()
        if run.update > run.saved_update:  # the interrupt hit the save of a completed chunk: save it again
            try:
                with _signals_held():
                    run.save()
            except KeyboardInterrupt:
                pass  # a second one: stop now; the save is atomic, the last checkpoint stands
        print(
            f"stopped at update {run.update}; {_last_good(run_dir)}. "
            f"Resume with: python -m bippo_jax.train resume={run_dir}",
            file=sys.stderr,
            flush=True,
        )
        if busy is not None and not busy.done.is_set():
            # A Ctrl-C while compiling, or a second one, left XLA working on a worker thread; the
            # interpreter's shutdown would abort under it, so leave at once (files are closed).
            for board in boards:
                board.close()
            sys.stdout.flush()
            os._exit(status)
        return status
    except (OSError, checkpoint.CheckpointError) as e:
        print(f"error: {e}; {_last_good(run_dir)}", file=sys.stderr)
        return FAILED
    finally:
        program.relay.target = None
        for board in boards:
            board.close()


def _finish(run: _Run, compile_s: float, train_s: float, trained_updates: int) -> int:
    """Final parameters, ``summary.json`` and the summary line (throughput of this process's updates)."""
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
