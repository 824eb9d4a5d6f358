"""MJX's line search as a ``while_loop`` (``bippo_jax.mjx_linesearch``) against MJX's own scan.

The loop forms on a toy batch whose members stop at different iterations or run into the
iteration cap; then Hopper's physics (contacts, 50 line-search iterations allowed) stepped
under both forms from the same states and actions (bit for bit here; to float rounding
where code generation differs).
"""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import solver

from bippo_jax import envs, mjx_linesearch

NUM_ENVS = 8
NUM_STEPS = 60


def test_envs_import_installs_the_while_loop():
    assert envs.MJX_LINESEARCH == "while"
    assert mjx_linesearch.in_use() == "while"
    assert solver._while_loop_scan is mjx_linesearch.while_loop_scan
    assert mjx_linesearch.mjx_scan() is not mjx_linesearch.while_loop_scan


@pytest.mark.parametrize("max_iter", [1, 4, 50])
def test_the_loop_forms_agree_on_a_batch_stopping_at_different_iterations(max_iter):
    """x ← 1.5 x + 1 while x < limit: members need 0, 1, 5 and 9 steps; x = −2 is a fixed point
    below its limit, so that member runs into the cap."""
    start = jnp.array([0.0, 3.0, 100.0, -2.0, 7.5], jnp.float32)
    limit = jnp.array([50.0, 4.0, 1.0, 1e4, 60.0], jnp.float32)

    def loop(form, x0, lim):
        state = {"x": x0, "steps": jnp.zeros((), jnp.int32)}
        return form(
            lambda s: s["x"] < lim, lambda s: {"x": 1.5 * s["x"] + 1.0, "steps": s["steps"] + 1}, state, max_iter
        )

    ours = jax.jit(jax.vmap(lambda x0, lim: loop(mjx_linesearch.while_loop, x0, lim)))(start, limit)
    theirs = jax.jit(jax.vmap(lambda x0, lim: loop(mjx_linesearch.mjx_scan(), x0, lim)))(start, limit)
    np.testing.assert_array_equal(ours["x"], theirs["x"])
    np.testing.assert_array_equal(ours["steps"], theirs["steps"])
    assert int(ours["steps"][3]) == max_iter
    primitives = str(jax.make_jaxpr(lambda x0, lim: loop(mjx_linesearch.while_loop_scan, x0, lim))(start[0], limit[0]))
    # Short searches keep MJX's scan (faster for Brax's Ant, 4 iterations); longer ones loop.
    assert ("scan" in primitives) == (max_iter <= mjx_linesearch.SCAN_UP_TO)
    assert int(ours["steps"][2]) == 0  # one that never searches keeps its value


def test_hopper_steps_as_under_mjx_scan():
    """NUM_STEPS steps of Hopper (falls, auto-resets included) under random actions."""
    env = envs.make_env("hopper", episode_length=1000)
    keys = jax.random.key_data(jax.random.split(jax.random.key(0), NUM_ENVS))
    actions = jax.random.uniform(jax.random.key(1), (NUM_STEPS, NUM_ENVS, env.action_size), minval=-1, maxval=1)

    def rollout(keys, actions):
        def step(state, action):
            state = env.step(state, action)
            return state, (state.pipeline_state.q, state.pipeline_state.qd, state.reward, state.done)

        return jax.lax.scan(step, env.reset(keys), actions)[1]

    ours = jax.jit(rollout)(keys, actions)  # traced with the while loop (installed at import)
    with mjx_linesearch.using(mjx_linesearch.mjx_scan()):
        theirs = jax.jit(rollout)(keys, actions)
    assert mjx_linesearch.in_use() == "while"
    assert float(jnp.max(jnp.abs(ours[1]))) > 0.1  # it moved
    # Bit for bit under XLA's default CPU flags and these; another code generation may round
    # the same operations differently (1 ulp of qd seen on the pendulum under this suite's flags).
    for name, a, b in zip(["q", "qd", "reward"], ours[:3], theirs[:3], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(np.asarray(ours[3]), np.asarray(theirs[3]), err_msg="done")


def run_python(code: str, value: str | None):
    env = {"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"}
    if value is not None:
        env[mjx_linesearch.VARIABLE] = value
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)


def test_the_variable_keeps_mjx_scan_or_names_the_allowed_values():
    code = "import bippo_jax.envs as e, bippo_jax.mjx_linesearch as m; print(e.MJX_LINESEARCH, m.in_use())"
    assert run_python(code, "scan").stdout.split()[-2:] == ["scan", "scan"]
    assert run_python(code, None).stdout.split()[-2:] == ["while", "while"]
    bad = run_python(code, "fast")
    assert bad.returncode != 0
    assert "BIPPO_JAX_MJX_LINESEARCH='fast': expected one of while, scan" in bad.stderr


def test_the_benchmark_reports_equal_trajectories_and_the_iterations(tmp_path, capsys):
    from benchmarks import mjx_linesearch as benchmark

    out = tmp_path / "linesearch.json"
    result = benchmark.main(
        ["--task", "inverted_pendulum", "--envs", "2", "--steps", "5", "--repeats", "1", "--out", str(out)]
    )
    assert json.loads(out.read_text())["task"] == "inverted_pendulum"
    assert result["ls_iterations"] == 50  # MuJoCo's default: Brax's pendulum sets none
    assert all(d["max_abs_diff"] <= 1e-5 for d in result["trajectories"].values())
    assert sum(result["ls_iterations_histogram"].values()) > 0
    assert max(result["ls_iterations_histogram"]) <= result["ls_iterations"]
    assert set(result["forms"]) == {"scan", "while"} and result["mjx_linesearch"] == "while"
    assert "trajectories bit-equal:" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        benchmark.main(["--steps", "0"])
    assert "--steps=0: expected a positive integer" in capsys.readouterr().err


def test_run_summaries_name_the_form_before_any_env_is_made():
    code = "import benchmarks.report as r; print(r.run_header()['mjx_linesearch'], r.metadata({})['mjx_linesearch'])"
    assert run_python(code, None).stdout.split()[-2:] == ["while", "while"]
    assert run_python(code, "scan").stdout.split()[-2:] == ["scan", "scan"]
