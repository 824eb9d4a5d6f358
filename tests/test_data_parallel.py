"""Data parallel training on 4 simulated CPU devices equals the 1-device run with the same envs.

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
