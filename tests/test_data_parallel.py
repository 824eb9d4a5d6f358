"""Data parallel training on 4 simulated CPU devices equals the 1-device run with the same envs,
and a run split over 4 devices checkpoints and resumes there bit for bit (elsewhere: refused).

XLA's host platform is split into 4 devices (``--xla_force_host_platform_device_count``),
which must be set before JAX starts, so the check runs in a subprocess. One BI-PPO program
(MAR η = 0.3, spring inverted pendulum, 8 envs) is trained with ``num_devices=1`` and with
``num_devices=4``; metrics and final parameters must agree to float tolerance (the device
count changes only the order of the cross-device sums), and the 4-device run's env state
must really be split over 4 devices.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

PROGRAM = """
import json
import bippo_jax  # before any JAX computation
import jax, numpy as np
from bippo_jax.config import make_config
from bippo_jax.train import make_train

assert jax.device_count() == 4, jax.devices()
base = dict(env="inverted_pendulum", backend="spring", method="bi", mechanism="mar", eta=0.3,
            total_steps=3 * 8 * 16, num_envs=8, unroll_length=16, seq_len=8, num_minibatches=2,
            update_epochs=2, episode_length=50)
out = {}
for n in (1, 4):
    state, metrics = make_train(make_config({**base, "num_devices": n}))(jax.random.PRNGKey(0))
    leaf = state.env.raw_obs
    out[n] = dict(
        metrics={k: np.asarray(v).tolist() for k, v in metrics.items()},
        params=[np.asarray(x).ravel().tolist() for x in jax.tree.leaves(state.params)],
        devices=len(leaf.sharding.device_set),
        shard_rows=sorted({s.data.shape[0] for s in leaf.addressable_shards}),
    )
try:
    make_config({**base, "num_envs": 6, "num_devices": 4})
    make_train(make_config({**base, "num_envs": 6, "num_devices": 4, "num_minibatches": 1, "unroll_length": 16}))
    out["error"] = None
except Exception as e:
    out["error"] = str(e)
print("RESULT" + json.dumps(out))
"""


def test_four_devices_train_what_one_device_trains():
    import numpy as np

    env = dict(os.environ)  # keeps conftest's XLA_FLAGS, adds the device split
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    result = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=800)
    assert result.returncode == 0, result.stderr[-3000:]
    (line,) = [x for x in result.stdout.splitlines() if x.startswith("RESULT")]
    out = json.loads(line[len("RESULT") :])
    one, four = out["1"], out["4"]
    assert one["devices"] == 1 and four["devices"] == 4
    assert four["shard_rows"] == [2]  # 8 envs, 2 per device
    for name, value in one["metrics"].items():
        np.testing.assert_allclose(four["metrics"][name], value, rtol=2e-4, atol=1e-5, err_msg=name)
    for a, b in zip(one["params"], four["params"], strict=True):
        np.testing.assert_allclose(b, a, rtol=2e-4, atol=1e-5)
    assert "num_envs=6 does not split over num_devices=4" in out["error"]


RESUME_PROGRAM = """
import json, os, shutil, sys
import bippo_jax
import jax
from bippo_jax import checkpoint
from bippo_jax.cli import main

out = sys.argv[1]
args = ["env=inverted_pendulum", "backend=spring", "method=bi", "mechanism=mar", "eta=0.3", f"total_steps={5 * 8 * 16}",
        "num_envs=8", "unroll_length=16", "seq_len=8", "num_minibatches=2", "update_epochs=2", "episode_length=50",
        "num_devices=0", "checkpoint_every=2", "keep_checkpoints=10", "tensorboard=false", f"out_dir={out}/full"]
assert main(args) == 0
(name,) = os.listdir(f"{out}/full")
full = f"{out}/full/{name}"
# the run as a kill after its checkpoint of update 2 leaves it (SIGKILL itself: tests/test_signals.py)
shutil.copytree(full, f"{out}/killed")
for c in checkpoint.list_checkpoints(f"{out}/killed"):
    if c.update > 2:
        shutil.rmtree(c.path)
os.remove(f"{out}/killed/summary.json")
assert main([f"resume={out}/killed"]) == 0
meta = checkpoint.read_meta(checkpoint.find(full).path)
print("RESULT" + json.dumps({"devices": meta["devices"], "sharded": len(jax.devices())}))
"""


def _with_devices(count: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={count}".strip()
    return env


def test_a_run_split_over_four_devices_resumes_on_four_bit_for_bit_and_is_refused_on_two(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", RESUME_PROGRAM, str(tmp_path)],
        env=_with_devices(4),
        capture_output=True,
        text=True,
        timeout=800,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (line,) = [x for x in result.stdout.splitlines() if x.startswith("RESULT")]
    assert json.loads(line[len("RESULT") :]) == {"devices": 4, "sharded": 4}
    (name,) = os.listdir(tmp_path / "full")
    full, killed = tmp_path / "full" / name, tmp_path / "killed"
    assert (killed / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    assert (killed / "params.msgpack").read_bytes() == (full / "params.msgpack").read_bytes()
    # num_devices=0 (every device) on a machine with 2: refused before compiling, nothing written
    before = sorted(os.listdir(killed / "checkpoints"))
    refused = subprocess.run(
        [sys.executable, "-m", "bippo_jax.train", f"resume={killed}"],
        env=_with_devices(2),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert refused.returncode == 2, refused.stderr[-2000:]
    assert "the run trained on 4 device(s) and would continue on 2" in refused.stderr
    assert sorted(os.listdir(killed / "checkpoints")) == before
