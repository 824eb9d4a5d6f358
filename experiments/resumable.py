"""A protocol grid as a host loop over chunks, which can pause before a deadline and resume.

A sweep program (one task and method, every run of its grid vmapped) can need longer than one
GPU job allows (10 minutes), and a call cut by its time limit returns nothing.
``run_grid`` runs ``make_protocol``'s stages as three compiled programs:

    init   -> chunk, chunk, ..., chunk (``eval_every`` updates and an evaluation each) -> finish

(the last chunk may hold fewer updates: one compiled chunk serves every chunk).

With a ``state_dir`` it saves the grid's whole carry after every chunk through
``bippo_jax.checkpoint`` (atomic and checksummed: a process killed mid-save keeps the previous
chunk's state). The carry holds the networks, the optimizer, the normalizer, the environments,
the beliefs, the keys and the best snapshot so far, so a resumed grid trains exactly as an
uninterrupted one. With a ``deadline`` it stops before a chunk that, at the pace of the last
one, would end past it; the same call made again resumes from the saved chunk. On the device
machine, files under an ignored path of the checkout outlive a call while the machine stays
warm, so chained calls can finish a grid that no single call could.

The saved state is identified by the program's spec (task, method, overrides, settings,
seeds, episodes): a state saved for another spec is refused, never silently continued.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import checkpoint, run_io
from bippo_jax.evaluate import ChunkRecord, Protocol, ProtocolResult


class GridStateError(Exception):
    """A saved grid state that does not belong to the program asked to resume it."""


class GridRun(NamedTuple):
    result: ProtocolResult | None  # numpy arrays [runs, ...]; None when paused before the end
    compile_s: float  # this call's compile of the three programs
    run_s: float  # device work over every call so far: the chunks and finish, saving excluded
    chunks_done: int
    num_chunks: int


def _stack_records(records: ChunkRecord | None, new: ChunkRecord) -> ChunkRecord:
    """Appends one chunk's record ([runs, ...]) on axis 1 of those so far ([runs, chunks, ...])."""
    new = jax.tree.map(lambda x: np.asarray(x)[:, None], new)
    if records is None:
        return new
    metrics = run_io.extend_history(records.metrics, new.metrics)  # a state saved before a metric existed
    rest = jax.tree.map(lambda a, b: np.concatenate([a, b], axis=1), records[1:], new[1:])
    return ChunkRecord(metrics, *rest)


_NOTES = (
    ("skipped_steps", "skipped a NaN/Inf gradient step"),  # update.finite_step
    ("belief_fallbacks", "replaced a non-finite belief"),  # belief.finite_or
)


def _skipped_note(metrics: dict[str, np.ndarray]) -> str:
    """For a chunk's log line: ", runs 3, 17 skipped a NaN/Inf gradient step" where runs did
    (``update.finite_step``), and ", runs 40 replaced a non-finite belief" where BI-PPO's belief
    fell back (``belief.finite_or``); "" where none did (also for a record saved before the
    metrics)."""
    notes = []
    for name, what in _NOTES:
        flags = np.asarray(metrics.get(name, 0.0))
        if np.any(flags > 0):
            runs = np.flatnonzero(np.any(flags.reshape(flags.shape[0], -1) > 0, axis=1))
            notes.append(f", runs {', '.join(map(str, runs))} {what}")
    return "".join(notes)


def _record_arrays(records: ChunkRecord) -> dict[str, np.ndarray]:
    arrays = {f"metric.{k}": v for k, v in records.metrics.items()}
    return arrays | {"eval_return": records.eval_return, "eval_update": records.eval_update}


def _records_from(arrays: dict[str, np.ndarray]) -> ChunkRecord:
    metrics = {k.removeprefix("metric."): v for k, v in arrays.items() if k.startswith("metric.")}
    return ChunkRecord(metrics, arrays["eval_return"], arrays["eval_update"])


def _same(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # tuples and lists alike


def saved_pace(meta: dict[str, Any], device_kind: str) -> float | None:
    """The seconds of the saved grid's last chunk, if it ran on ``device_kind``; else None.

    A pace from another kind of device says nothing about this one (a 2-core CPU's chunk of
    20 minutes would keep an H200, where it takes a minute, from starting any), so the first
    chunk after such a resume starts unless the deadline has passed, as a fresh grid's does.
    States saved before the device was recorded count as another kind.
    """
    return meta["chunk_s"] if meta.get("device") == device_kind else None


def run_grid(
    protocol: Protocol,
    keys: jax.Array,
    etas: jax.Array,
    sigmas: jax.Array,
    *,
    state_dir: str | None = None,
    identity: dict[str, Any] | None = None,
    deadline: float | None = None,
    turn: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
    log: Callable[[str], None] = lambda message: None,
    clock: Callable[[], float] = time.time,
    device_kind: str | None = None,
) -> GridRun:
    """``protocol`` vmapped over the runs (keys, etas, sigmas [runs]), chunk by chunk.

    ``state_dir``: save the carry there after every chunk and resume from the latest saved
    chunk (GridStateError if it was saved for another ``identity``). ``deadline``: a
    ``time.time()`` after which no chunk (or the finish) is started if the last chunk's pace
    says it would end later, and no first chunk once it has passed (a program that waited
    for its turn past it runs nothing); the grid then returns with ``result=None``.
    ``turn()`` wraps the device work (``experiments.workers.device_turn``); ``clock`` is
    the time ``deadline`` is compared with; ``device_kind`` (default: the first device's) is
    saved with the pace, which a resumed grid trusts only on the same kind (``saved_pace``).
    """
    device_kind = device_kind or jax.devices()[0].device_kind
    init = jax.jit(jax.vmap(protocol.init))
    chunk = jax.jit(jax.vmap(protocol.chunk, in_axes=(0, 0, None)))
    finish = jax.jit(jax.vmap(protocol.finish))
    num_chunks = protocol.num_chunks

    start = time.perf_counter()
    carry_shape = jax.eval_shape(init, keys, etas, sigmas)
    index_shape = jax.ShapeDtypeStruct((), jnp.int32)
    record_shape = jax.eval_shape(chunk, carry_shape, keys, index_shape)[1]
    records_shape = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((x.shape[0], num_chunks) + x.shape[1:], x.dtype), record_shape
    )
    saved = None
    if state_dir and checkpoint.list_checkpoints(state_dir):  # refuse another program's state before compiling
        saved = checkpoint.find(state_dir, "latest")
        meta = checkpoint.read_meta(saved.path)["config"]
        if not _same(meta.get("identity"), identity):
            raise GridStateError(
                f"{state_dir} holds the state of another program ({meta.get('identity')}), not of {identity}: "
                "give another state folder or remove it"
            )
    compiled_init = init.lower(keys, etas, sigmas).compile() if saved is None else None  # resumed: not needed
    compiled_chunk = chunk.lower(carry_shape, keys, index_shape).compile()
    compiled_finish = finish.lower(carry_shape, keys, records_shape).compile()
    compile_s = time.perf_counter() - start
    log(f"compiled {keys.shape[0]} runs in {compile_s:.1f} s")

    done, records, run_s, chunk_s = 0, None, 0.0, None
    if saved is not None:
        carry, arrays, _ = checkpoint.restore(saved.path, carry_shape)
        done, run_s, chunk_s = meta["chunks_done"], meta["run_s"], saved_pace(meta, device_kind)
        records = _records_from(arrays) if done else None
        log(f"resumed from chunk {done} of {num_chunks} ({saved.path})")
    else:
        carry = compiled_init(keys, etas, sigmas)

    def out_of_time() -> bool:
        if deadline is None:
            return False
        # Before the first chunk of a fresh grid, or of one saved on another kind of device,
        # its length is unknown (0 here): it starts unless the deadline has passed.
        return clock() + 1.2 * (chunk_s or 0.0) > deadline

    def pause_reason(what: str) -> str:
        pace = f"at 1.2 × the last chunk's {chunk_s:.1f} s " if chunk_s else ""
        return f"paused after chunk {done} of {num_chunks}: {what} would end {pace}past the deadline"

    with turn():
        for index in range(done, num_chunks):
            if out_of_time():
                log(pause_reason("the next"))
                return GridRun(None, compile_s, run_s, done, num_chunks)
            begin = time.perf_counter()
            carry, record = compiled_chunk(carry, keys, jnp.int32(index))
            records = _stack_records(records, jax.device_get(record))  # waits for the chunk
            chunk_s = time.perf_counter() - begin
            run_s += chunk_s
            done = index + 1
            log(f"chunk {done} of {num_chunks} in {chunk_s:.1f} s" + _skipped_note(record.metrics))
            if state_dir:
                checkpoint.save(
                    state_dir,
                    carry,
                    update=int(np.asarray(carry.state.update)[0]),
                    score=math.nan,
                    config=dict(identity=identity, chunks_done=done, run_s=run_s, chunk_s=chunk_s, device=device_kind),
                    metrics=_record_arrays(records),
                    keep=1,
                )
        if out_of_time():  # finish executes the best parameters: less than a chunk
            log(pause_reason("the finish"))
            return GridRun(None, compile_s, run_s, done, num_chunks)
        begin = time.perf_counter()
        result = jax.device_get(compiled_finish(carry, keys, records))
        run_s += time.perf_counter() - begin
    return GridRun(result, compile_s, run_s, done, num_chunks)
