"""Full-state checkpoints of a run: save, keep the latest N and the best, verify, restore.

A checkpoint is a folder ``RUN_DIR/checkpoints/ckpt_<update>/`` holding

  state/        the whole ``TrainState`` pytree (every network's parameters, the optimizer
                state, the normalizer statistics, the environments' and beliefs' carry,
                the RNG key, the update counter), written by orbax-checkpoint;
  metrics.npz   the per-update metrics of the run so far ([seeds, updates] each);
  meta.json     the sidecar: the resolved config, the update, the score (the evaluation
                return, else the latest training return, averaged over seeds), versions,
                and the sha256 of every other file, checked on load.

Writing is atomic: everything goes into ``ckpt_<update>.tmp-<pid>/`` first and the folder is
renamed into place only once complete, so a run killed mid-save leaves the previous
checkpoints intact and no half-written one under a final name (leftover ``.tmp-`` folders
are ignored and removed by the next save). Nothing here is traced.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import re
import shutil
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

SUBDIR = "checkpoints"
META = "meta.json"
_NAME = re.compile(r"^ckpt_(\d+)$")
FORMAT_VERSION = 1


class CheckpointError(Exception):
    """A checkpoint that is missing, incomplete, corrupted or cannot be written."""


@dataclasses.dataclass(frozen=True)
class CheckpointInfo:
    path: str
    update: int
    score: float


def checkpoint_dir(run_dir: str) -> str:
    return os.path.join(run_dir, SUBDIR)


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _files(root: str) -> list[str]:
    """Every file below ``root`` except the sidecar, as sorted relative paths."""
    out = []
    for folder, _, names in os.walk(root):
        out += [os.path.relpath(os.path.join(folder, n), root) for n in names]
    return sorted(p for p in out if p != META)


def _fsync_dir(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _without_empty(tree: Any) -> Any:
    """Zero-size leaves (MJX keeps a few, e.g. ``act`` of a model without actuator state)
    carry no data and orbax refuses them: they are saved as None and rebuilt from shapes."""
    return jax.tree.map(lambda x: None if x.size == 0 else x, tree)


def _checkpointer():
    import orbax.checkpoint as ocp  # imported lazily: it starts threads and is slow to import

    return ocp, ocp.Checkpointer(ocp.StandardCheckpointHandler())


def save(
    run_dir: str,
    state: Any,
    *,
    update: int,
    score: float,
    config: Mapping[str, Any],
    metrics: Mapping[str, np.ndarray],
    keep: int,
    devices: int | None = None,
) -> str:
    """Writes the checkpoint of ``update`` atomically, then prunes to the latest ``keep`` plus the best.

    Returns its path. An existing checkpoint of the same update is left as it is (the state
    of one update is one state). ``devices``: how many devices the state was split over
    (the sidecar's ``devices``; a resume checks it). Raises CheckpointError if anything
    cannot be written.
    """
    root = checkpoint_dir(run_dir)
    final = os.path.join(root, f"ckpt_{update:06d}")
    if os.path.isdir(final):
        return final
    tmp = f"{final}.tmp-{os.getpid()}"
    try:
        os.makedirs(root, exist_ok=True)
        _remove_partial(root)
        os.makedirs(tmp)
        ocp, checkpointer = _checkpointer()
        # orbax accepts absolute paths only (a relative out_dir, e.g. the default "runs", is fine)
        checkpointer.save(
            os.path.abspath(os.path.join(tmp, "state")), args=ocp.args.StandardSave(_without_empty(state))
        )
        np.savez(os.path.join(tmp, "metrics.npz"), **{k: np.asarray(v) for k, v in metrics.items()})
        meta = {
            "format": FORMAT_VERSION,
            "update": int(update),
            "score": None if math.isnan(score) else float(score),
            "config": dict(config),
            "saved_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "jax": jax.__version__,
            **({"devices": int(devices)} if devices is not None else {}),
            "sha256": {p: _sha256(os.path.join(tmp, p)) for p in _files(tmp)},
        }
        with open(os.path.join(tmp, META), "w") as f:
            json.dump(meta, f, indent=2, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        _fsync_dir(root)
    except Exception as e:  # a full disk surfaces as OSError, or as orbax's/tensorstore's own error
        shutil.rmtree(tmp, ignore_errors=True)
        reason = e.strerror if isinstance(e, OSError) and e.strerror else e
        raise CheckpointError(f"cannot write checkpoint {final}: {reason}") from None
    except BaseException:  # Ctrl-C or an orbax error mid-save: no half-written folder stays
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    prune(run_dir, keep)
    return final


def _remove_partial(root: str) -> None:
    for name in os.listdir(root):
        if ".tmp-" in name:
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)


def read_meta(path: str) -> dict[str, Any]:
    """The sidecar of checkpoint ``path`` after checking every file against its sha256.

    Raises CheckpointError naming the checkpoint and the first missing or altered file.
    """
    try:
        with open(os.path.join(path, META)) as f:
            meta = json.load(f)
        recorded = meta["sha256"]
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} is incomplete or corrupted: {META} is missing") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupted: {META} is unreadable ({e})") from None
    if not isinstance(meta.get("format"), int) or meta["format"] > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format {meta.get('format')!r}; this version of bippo_jax reads format "
            f"{FORMAT_VERSION} and older: it was written by a newer version"
        )
    present = set(_files(path))
    for rel, digest in recorded.items():
        if rel not in present:
            raise CheckpointError(f"checkpoint {path} is corrupted: {rel} is missing")
        if _sha256(os.path.join(path, rel)) != digest:
            raise CheckpointError(f"checkpoint {path} is corrupted: {rel} does not match its sha256")
    return meta


def _score(meta: Mapping[str, Any]) -> float:
    return math.nan if meta.get("score") is None else float(meta["score"])


def list_checkpoints(run_dir: str) -> list[CheckpointInfo]:
    """Complete checkpoints of a run (with a sidecar; not verified), oldest first."""
    root = checkpoint_dir(run_dir)
    if not os.path.isdir(root):
        return []
    found = []
    for name in os.listdir(root):
        match = _NAME.match(name)
        if not match:
            continue
        path = os.path.join(root, name)
        try:
            with open(os.path.join(path, META)) as f:
                score = _score(json.load(f))
        except (OSError, ValueError):
            score = math.nan  # read_meta says what is wrong when it is loaded
        found.append(CheckpointInfo(path=path, update=int(match.group(1)), score=score))
    return sorted(found, key=lambda c: c.update)


def best(checkpoints: list[CheckpointInfo]) -> CheckpointInfo | None:
    """The checkpoint with the highest score (the latest among equals); None if none has one."""
    scored = [c for c in checkpoints if not math.isnan(c.score)]
    return max(scored, key=lambda c: (c.score, c.update)) if scored else None


def prune(run_dir: str, keep: int) -> None:
    """Deletes all but the latest ``keep`` checkpoints and the best one."""
    checkpoints = list_checkpoints(run_dir)
    kept = {c.path for c in checkpoints[-keep:]}
    top = best(checkpoints)
    if top is not None:
        kept.add(top.path)
    for c in checkpoints:
        if c.path not in kept:
            shutil.rmtree(c.path, ignore_errors=True)


def find(run_dir: str, which: str = "latest") -> CheckpointInfo:
    """The ``latest`` or ``best`` checkpoint of a run, or the one of update ``which`` (digits)."""
    checkpoints = list_checkpoints(run_dir)
    if not checkpoints:
        raise CheckpointError(f"no checkpoint in {checkpoint_dir(run_dir)}")
    if which == "latest":
        return checkpoints[-1]
    if which == "best":
        return best(checkpoints) or checkpoints[-1]
    chosen = [c for c in checkpoints if which.isdigit() and c.update == int(which)]
    if not chosen:
        updates = ", ".join(str(c.update) for c in checkpoints)
        raise CheckpointError(f"checkpoint {which!r} not found in {run_dir}; use latest, best or one of {updates}")
    return chosen[0]


def restore(path: str, abstract_state: Any) -> tuple[Any, dict[str, np.ndarray], dict[str, Any]]:
    """Loads checkpoint ``path`` into the structure of ``abstract_state`` (e.g. ``jax.eval_shape``
    of the trainer's init); returns (state, metrics so far, sidecar). Verifies checksums first."""
    meta = read_meta(path)
    device = jax.devices()[0]
    sharding = jax.sharding.SingleDeviceSharding(device)
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract_state)
    ocp, checkpointer = _checkpointer()
    try:
        args = ocp.args.StandardRestore(_without_empty(target))
        restored = checkpointer.restore(os.path.abspath(os.path.join(path, "state")), args=args)
        with np.load(os.path.join(path, "metrics.npz")) as data:
            metrics = {k: data[k] for k in data.files}
    except Exception as e:  # the files matched their checksums, so the structure differs
        raise CheckpointError(f"checkpoint {path} does not fit this program's state: {e}") from None
    values = iter(jax.tree.leaves(restored))
    leaves, treedef = jax.tree.flatten(target)
    state = treedef.unflatten([np.zeros(x.shape, x.dtype) if x.size == 0 else np.asarray(next(values)) for x in leaves])
    # Uncommitted to a device, like the outputs of the trainer's init: a program compiled for a
    # fresh state then serves the restored one too (committed arguments change its signature).
    return jax.device_put(state), metrics, meta
