"""Host-side run output: the run folder, progress lines, the metrics CSV, TensorBoard event
files, final parameters, and finding where a run first went NaN/Inf.

Nothing here is traced. Files are written to a temporary name and renamed into place, so
a run killed mid-write never leaves a half-written file under the final name.
"""

from __future__ import annotations

import csv
import datetime
import io
import math
import os
import re
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from flax import serialization


class RunDirError(OSError):
    """The output folder cannot be created or written."""


def make_run_dir(out_dir: str, name: str) -> str:
    """Creates ``out_dir/name-YYYYmmdd-HHMMSS`` and checks that it is writable."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = os.path.join(out_dir, f"{name}-{stamp}")
    suffix = 1
    while os.path.exists(path):
        suffix += 1
        path = os.path.join(out_dir, f"{name}-{stamp}-{suffix}")
    try:
        os.makedirs(path)
    except OSError as e:
        raise RunDirError(f"out_dir={out_dir!r} is not writable: {e.strerror or e}") from None
    return check_writable(path, f"out_dir={out_dir!r}")


def check_writable(path: str, what: str | None = None) -> str:
    """Returns ``path`` after writing and removing a probe file in it (RunDirError if that fails)."""
    try:
        probe = os.path.join(path, ".write-test")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise RunDirError(f"{what or repr(path)} is not writable: {e.strerror or e}") from None
    return path


def write_atomic(path: str, data: bytes | str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def metrics_rows(metrics: Mapping[str, np.ndarray], num_seeds: int, seed: int) -> list[dict[str, Any]]:
    """Flattens metrics ([U] or [S, U] arrays) into CSV rows, one per (seed, update)."""
    arrays = {k: np.asarray(v).reshape(num_seeds, -1) for k, v in metrics.items()}
    num_updates = next(iter(arrays.values())).shape[1]
    rows = []
    for s in range(num_seeds):
        for u in range(num_updates):
            row = {"seed_index": s, "seed": seed, "update": u + 1}
            row.update({k: float(v[s, u]) for k, v in arrays.items()})
            rows.append(row)
    return rows


def write_metrics_csv(path: str, rows: list[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, buffer.getvalue())


def write_params(path: str, tree: Any) -> None:
    write_atomic(path, serialization.to_bytes(tree))


def first_failure(metrics: Mapping[str, np.ndarray], order: Sequence[str] = ()) -> tuple[str, int] | None:
    """(metric name, 1-based update) of the earliest NaN/Inf, or None.

    Metrics named ``*_finite`` are health flags: 0 marks the failure. Several failures at
    the same update are ranked by ``order`` (the order in which an update computes them),
    names not in it last.
    """
    earliest = None
    for name, value in metrics.items():
        value = np.asarray(value)
        value = value.reshape(-1, value.shape[-1])
        bad = (value == 0) if name.endswith("_finite") else ~np.isfinite(value)
        if bad.any():
            update = int(np.argmax(bad.any(0))) + 1
            rank = (update, order.index(name) if name in order else len(order))
            if earliest is None or rank < earliest[0]:
                earliest = (rank, name)
    return None if earliest is None else (earliest[1], earliest[0][0])


def extend_history(history: Mapping[str, np.ndarray], new: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``history`` (name -> [runs, updates so far]) with ``new`` ([runs, more]) appended on
    axis 1. A metric that ``history`` lacks, saved before the metric existed, reads 0 there:
    only ``skipped_steps`` and ``belief_fallbacks`` were added so. A run saved before the
    first whose parameters stayed finite skipped no step (a NaN/Inf gradient made every
    parameter NaN then); one saved before the second whose imputer state stayed finite never
    fell back (a non-finite belief was carried on then, and ``imputer_state_finite`` says so)."""
    if not history:
        return dict(new)
    updates_so_far = np.asarray(next(iter(history.values()))).shape[1]

    def earlier(name, value):
        if name in history:
            return np.asarray(history[name])
        return np.zeros(value.shape[:1] + (updates_so_far,) + value.shape[2:], value.dtype)

    return {k: np.concatenate([earlier(k, np.asarray(v)), np.asarray(v)], axis=1) for k, v in new.items()}


def best_episode_return(metrics: Mapping[str, np.ndarray]) -> float:
    """The highest ``episode_return`` over updates after the first finished episode (NaN if none).

    Before any episode ends the metric holds its placeholder 0, which must not count.
    """
    returns = np.asarray(metrics["episode_return"])
    seen = np.cumsum(np.asarray(metrics["episodes"]), axis=-1) > 0
    return float(np.max(returns[seen])) if seen.any() else math.nan


class Progress:
    """Prints one line per ``every`` updates from ``jax.debug.callback`` calls.

    Under ``vmap`` (several seeds or settings) the callback fires once per element with
    the same update; those calls arrive together, so they are buffered and averaged.
    """

    def __init__(self, num_updates: int, steps_per_update: int, every: int, stream=None):
        self.num_updates = num_updates
        self.steps_per_update = steps_per_update
        self.every = every
        self.stream = stream or sys.stdout
        self._buffer: list[Mapping[str, Any]] = []
        self._first: tuple[float, int] | None = None
        self._arrived = 0.0

    def __call__(self, metrics: Mapping[str, Any]) -> None:
        if self._buffer and float(metrics["env_steps"]) != float(self._buffer[0]["env_steps"]):
            self.flush()
        if not self._buffer:
            self._arrived = time.perf_counter()  # when this update finished on the device
        self._buffer.append({k: float(np.asarray(v)) for k, v in metrics.items()})

    def flush(self) -> None:
        if not self._buffer:
            return
        rows, self._buffer = self._buffer, []
        update = int(round(rows[0]["env_steps"] / self.steps_per_update))
        now = self._arrived
        if self._first is None:
            self._first = (now, update)
        if update % self.every and update != self.num_updates:
            return
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        start_time, start_update = self._first
        elapsed = now - start_time
        rate = (update - start_update) * self.steps_per_update * len(rows) / elapsed if elapsed > 0 else math.nan
        eta_s = (self.num_updates - update) * self.steps_per_update * len(rows) / rate if rate > 0 else math.nan
        line = (
            f"update {update:>5}/{self.num_updates}  steps {int(mean['env_steps']):>11,}"
            f"  steps/s {rate:>9,.0f}  return {mean['episode_return']:9.2f}"
            f"  model_nll {mean['model_nll']:8.3f}  imputation_mse {mean['imputation_mse']:.4f}"
        )
        if "eval_return" in mean:
            line += f"  eval {mean['eval_return']:9.2f}"
        if math.isfinite(eta_s):
            line += f"  eta {eta_s:5.0f}s"
        print(line, file=self.stream, flush=True)


class TensorBoard:
    """Scalars of every update into TensorBoard event files in the run folder (tensorboardX).

    The step is the env step; with several seeds, each metric is the mean over seeds. On a
    resumed run ``purge_step`` drops events a killed run wrote after its last checkpoint.
    """

    def __init__(self, run_dir: str, purge_step: int | None = None):
        from tensorboardX import SummaryWriter  # a Brax dependency; imported only when used

        self._writer = SummaryWriter(logdir=run_dir, purge_step=purge_step, flush_secs=30)

    def write(self, metrics: Mapping[str, np.ndarray]) -> None:
        """``metrics``: name -> [seeds, updates] for the updates of one chunk."""
        for step, scalars in mean_over_seeds(metrics):
            for tag, value in scalars.items():
                self._writer.add_scalar(tag, value, step)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def mean_over_seeds(metrics: Mapping[str, np.ndarray]) -> list[tuple[int, dict[str, float]]]:
    """``metrics`` name -> [seeds, updates] as (env step, {"train/<name>": mean over seeds})
    per update: what TensorBoard and W&B log."""
    means = {k: np.asarray(v, np.float64).mean(0) for k, v in metrics.items()}
    return [
        (int(step), {f"train/{name}": float(value[u]) for name, value in means.items() if name != "env_steps"})
        for u, step in enumerate(means["env_steps"])
    ]


class WandB:
    """The TensorBoard scalars, logged to a Weights & Biases run (``wandb=PROJECT``).

    The W&B run's id is the run folder's name, so a resumed run continues the same W&B run;
    its files go into the run folder (``WANDB_MODE=offline``: only there, no network needed).
    """

    def __init__(self, run_dir: str, project: str, config: dict[str, Any]):
        import wandb  # optional (pip install .[wandb]); config.validate checks it is there

        name = os.path.basename(os.path.normpath(run_dir))
        run_id = re.sub(r"[^A-Za-z0-9_-]", "_", name)[-64:]
        self._run = wandb.init(project=project, name=name, id=run_id, dir=run_dir, config=config, resume="allow")

    def write(self, metrics: Mapping[str, np.ndarray]) -> None:
        for step, scalars in mean_over_seeds(metrics):
            self._run.log(scalars, step=step)

    def close(self) -> None:
        self._run.finish()


class Heartbeat:
    """Prints ``message`` with the elapsed time every ``every`` seconds until stopped (a context
    manager), so that a long compilation never leaves the user without output."""

    def __init__(self, message: str, every: float = 30.0, stream=None):
        self.message, self.every, self.stream = message, every, stream or sys.stdout
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        start = time.perf_counter()
        while not self._stop.wait(self.every):
            print(f"{self.message} ({time.perf_counter() - start:.0f}s)", file=self.stream, flush=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
