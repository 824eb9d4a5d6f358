"""Real signals to a running ``python -m bippo_jax.train``, in subprocesses.

SIGINT and SIGTERM finish the chunk in flight, save it and exit (130, 143); one that
arrives while a checkpoint is written lets the write finish; SIGKILL in the middle of
writing a checkpoint leaves the previous one loadable; a second SIGINT exits at
once with the last checkpoint intact. Each interrupted run is then resumed and must give
the uninterrupted run's metrics byte for byte. One tiny BI-PPO config (the spring backend:
the cheapest env to compile), checkpointed after every update; the processes share a
persistent compilation cache, so only the first one compiles.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from bippo_jax import checkpoint

UPDATES = 40
ARGS = [
    "method=bi",
    "backend=spring",
    "num_envs=4",
    "unroll_length=8",
    "seq_len=8",
    "num_minibatches=1",
    "update_epochs=1",
    f"total_steps={UPDATES * 32}",
    "episode_length=20",
    "checkpoint_every=1",
    f"keep_checkpoints={UPDATES + 1}",
    "log_every=10",
    "tensorboard=false",
]
# The SIGKILL and SIGTERM-mid-save tests' process: checkpoint.save stalls after the state is
# written into its temporary folder and before the metrics and the rename, on the save of
# update STALL_AT; an interrupt there becomes a writer's error, as one inside orbax does.
STALL_AT = 3
STALLING_MAIN = f"""
import os, sys, time
import numpy as np
from bippo_jax import checkpoint
savez = np.savez
def stalling_savez(path, **arrays):
    if "ckpt_{STALL_AT:06d}" in str(path):
        open(os.environ["STALL_MARKER"], "w").close()
        try:
            time.sleep(float(os.environ.get("STALL_S", "600")))
        except KeyboardInterrupt as e:  # as orbax's writer threads turn an interrupt into their own error
            raise RuntimeError("interrupted inside the checkpoint writer") from e
    return savez(path, **arrays)
checkpoint.np.savez = stalling_savez
from bippo_jax.cli import main
sys.exit(main(sys.argv[1:]))
"""

# The SIGINT/SIGTERM test's process: after the save of each update from STALL_AT on, a pause
# of PACE_S seconds, so that the signal sent once that update is saved reaches a run still
# going however loaded the machine (unpaced, its 40 updates can all end before the signal:
# seen once under the full suite on 2 cores).
PACED_MAIN = f"""
import os, sys, time
from bippo_jax import checkpoint
save = checkpoint.save
def paced_save(*args, update, **kwargs):
    path = save(*args, update=update, **kwargs)
    if update >= {STALL_AT}:
        time.sleep(float(os.environ.get("PACE_S", "0.5")))
    return path
checkpoint.save = paced_save
from bippo_jax.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def environment(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax_cache")
    return {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }


def start(environment, out_dir, *extra, code=None, env_extra=None) -> subprocess.Popen:
    entry = ["-c", code] if code else ["-m", "bippo_jax.train"]
    return subprocess.Popen(
        [sys.executable, *entry, *ARGS, f"out_dir={out_dir}", *extra],
        env={**environment, **(env_extra or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(process: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    _, err = process.communicate(timeout=timeout)
    return process.returncode, err


def run_dir_of(out_dir) -> str:
    (name,) = os.listdir(out_dir)
    return os.path.join(out_dir, name)


def wait_until(condition, process: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None:
            raise AssertionError(f"the run ended ({process.returncode}) first: {process.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError("timed out waiting for the run")
        time.sleep(0.05)


def has_checkpoint(out_dir, update: int):
    def check():
        names = os.listdir(out_dir)
        return bool(names) and any(c.update >= update for c in checkpoint.list_checkpoints(run_dir_of(out_dir)))

    return check


def metrics_of(run_dir) -> bytes:
    with open(os.path.join(run_dir, "metrics.csv"), "rb") as f:
        return f.read()


def resume(environment, run_dir) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "bippo_jax.train", f"resume={run_dir}"],
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]


@pytest.fixture(scope="module")
def uninterrupted(environment, tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    status, err = finish(start(environment, out))
    assert status == 0, err[-2000:]
    return run_dir_of(out)


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_saves_the_chunk_exits_and_resume_gives_the_uninterrupted_run(
    environment, uninterrupted, tmp_path, signum, status
):
    process = start(environment, tmp_path, code=PACED_MAIN)
    wait_until(has_checkpoint(tmp_path, STALL_AT), process)
    process.send_signal(signum)
    code, err = finish(process)
    assert code == status, err[-2000:]
    assert "stopped at update" in err and "resume=" in err
    run_dir = run_dir_of(tmp_path)
    saved = checkpoint.list_checkpoints(run_dir)
    assert saved and saved[-1].update < UPDATES and not os.path.exists(os.path.join(run_dir, "summary.json"))
    resume(environment, run_dir)
    assert metrics_of(run_dir) == metrics_of(uninterrupted)


def test_sigkill_mid_checkpoint_leaves_the_previous_one_and_resume_gives_the_uninterrupted_run(
    environment, uninterrupted, tmp_path
):
    marker = tmp_path / "stalled"
    out = tmp_path / "runs"
    process = start(environment, out, code=STALLING_MAIN, env_extra={"STALL_MARKER": str(marker)})
    wait_until(marker.exists, process)
    process.kill()  # SIGKILL: no handler runs, the temporary folder stays half written
    process.communicate(timeout=60)
    run_dir = run_dir_of(out)
    root = checkpoint.checkpoint_dir(run_dir)
    assert any(".tmp-" in name for name in os.listdir(root))  # the half-written save of update 3
    assert [c.update for c in checkpoint.list_checkpoints(run_dir)] == [1, 2]
    checkpoint.read_meta(checkpoint.find(run_dir).path)  # the previous one verifies
    resume(environment, run_dir)
    assert not any(".tmp-" in name for name in os.listdir(root))
    assert metrics_of(run_dir) == metrics_of(uninterrupted)


def test_a_sigterm_while_a_checkpoint_is_written_lets_it_finish_then_stops(environment, uninterrupted, tmp_path):
    marker = tmp_path / "stalled"
    out = tmp_path / "runs"
    stall = {"STALL_MARKER": str(marker), "STALL_S": "3"}
    process = start(environment, out, code=STALLING_MAIN, env_extra=stall)
    wait_until(marker.exists, process)
    process.send_signal(signal.SIGTERM)  # inside the save of update 3
    code, err = finish(process)
    assert code == 143, err[-2000:]
    run_dir = run_dir_of(out)
    assert [c.update for c in checkpoint.list_checkpoints(run_dir)] == [1, 2, 3]  # finished, not torn
    checkpoint.read_meta(checkpoint.find(run_dir).path)
    resume(environment, run_dir)
    assert metrics_of(run_dir) == metrics_of(uninterrupted)


def test_a_second_sigint_exits_at_once_with_the_last_checkpoint_intact(environment, uninterrupted, tmp_path):
    process = start(environment, tmp_path)
    wait_until(has_checkpoint(tmp_path, 3), process)
    process.send_signal(signal.SIGINT)
    time.sleep(0.01)
    process.send_signal(signal.SIGINT)
    sent = time.monotonic()
    code, err = finish(process, timeout=60)
    assert code == 130, err[-2000:]
    assert time.monotonic() - sent < 20  # at once: no further chunks, no retries
    run_dir = run_dir_of(tmp_path)
    latest = checkpoint.find(run_dir)
    checkpoint.read_meta(latest.path)  # its checksums hold
    resume(environment, run_dir)
    assert metrics_of(run_dir) == metrics_of(uninterrupted)
