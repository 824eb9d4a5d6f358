"""Host-side run output: best return, NaN detection, progress lines, atomic writes."""

from __future__ import annotations

import io

import numpy as np

from bippo_jax import run_io


def test_best_episode_return_ignores_updates_before_the_first_episode():
    metrics = {"episode_return": np.array([0.0, 0.0, -5.0, -3.0]), "episodes": np.array([0, 0, 4, 0])}
    assert run_io.best_episode_return(metrics) == -3.0
    assert np.isnan(run_io.best_episode_return({"episode_return": np.zeros(2), "episodes": np.zeros(2)}))


def test_first_failure_names_metric_and_earliest_update():
    metrics = {
        "value_loss": np.array([[1.0, 2.0, np.nan], [1.0, 1.0, 1.0]]),
        "model_nll": np.array([[0, 0, 0], [0, np.inf, 0]]),
    }
    assert run_io.first_failure(metrics) == ("model_nll", 2)
    assert run_io.first_failure({"x": np.ones((2, 3))}) is None


def test_first_failure_reads_health_flags_and_ranks_one_update_by_order():
    metrics = {
        "value_loss": np.array([1.0, np.nan, np.nan]),
        "params_finite": np.array([1.0, 0.0, 0.0]),
        "imputer_state_finite": np.array([1.0, 1.0, 0.0]),
    }
    order = ("imputer_state_finite", "value_loss", "params_finite")
    assert run_io.first_failure(metrics, order) == ("value_loss", 2)
    assert run_io.first_failure({"params_finite": np.ones(3)}, order) is None
    assert run_io.first_failure({k: v[2:] for k, v in metrics.items()}, order) == ("imputer_state_finite", 1)


def test_progress_averages_vmapped_calls_of_one_update_and_prints_every_k():
    out = io.StringIO()
    progress = run_io.Progress(num_updates=4, steps_per_update=10, every=2, stream=out)
    base = {"model_nll": 0.0, "imputation_mse": 0.0}
    for update in range(1, 5):
        for seed_return in (1.0, 3.0):  # two vmapped seeds report the same update
            progress({**base, "env_steps": 10 * update, "episode_return": seed_return * update})
    progress.flush()
    lines = out.getvalue().splitlines()
    assert [line.split()[1] for line in lines] == ["2/4", "4/4"]
    assert "return      4.00" in lines[0] and "return      8.00" in lines[1]


def test_write_atomic_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "config.json"
    run_io.write_atomic(str(path), "{}")
    run_io.write_atomic(str(path), b"{1}")
    assert path.read_bytes() == b"{1}" and [p.name for p in tmp_path.iterdir()] == ["config.json"]
