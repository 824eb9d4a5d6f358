"""The throughput benchmark's tiny headline suite: every row measured, JSON complete, numbers sane.

Runs ``benchmarks.throughput.main`` in this process (ceiling rows, the oracle ``ppo``, ``bi``
and BI's filter alone; Brax's PPO is skipped to keep it short) with the persistent
compilation cache allowed, so a rerun on the same machine mostly loads compiled programs.
"""

from __future__ import annotations

import glob
import json
import math

import pytest

from benchmarks import throughput

ROW_KEYS = {"name", "kind", "env", "num_envs", "num_seeds", "obs_dim", "env_steps", "run_s", "steps_per_s",
            "steps_per_s_per_seed", "compile_s", "ratio_to_ceiling", "ratio_to_brax"}  # fmt: skip
META_KEYS = {"device", "device_kind", "jax", "jaxlib", "brax", "mujoco", "date", "git_commit", "config", "suite"}


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("throughput")
    args = ["--suite", "headline", "--tiny", "--methods", "ppo,no_such_method,bi", "--no-brax", "--compile-cache"]
    assert throughput.main([*args, "--out", str(out)]) == 0
    (path,) = glob.glob(f"{out}/headline-*.json")
    assert glob.glob(f"{out}/headline-*.png")
    with open(path) as f:
        return json.load(f)


def test_json_names_device_versions_and_config(result):
    assert META_KEYS <= set(result)
    assert result["suite"] == "headline" and result["errors"] == []
    assert result["config"]["methods"] == ["ppo", "bi"]  # an unknown method is skipped with a printed line


def test_every_row_is_measured_with_positive_finite_numbers(result):
    rows = {r["name"]: r for r in result["rows"]}
    expected = {"ceiling", "ceiling+corruption", "ppo", "bi", "bi_filter_rollout", "bi_filter_update"}
    assert set(rows) == expected
    for r in rows.values():
        assert ROW_KEYS <= set(r), r["name"]
        assert r["env"] == "inverted_pendulum" and r["num_envs"] == 16 and r["obs_dim"] == 4
        for key in ("steps_per_s", "compile_s", "run_s", "env_steps"):
            assert math.isfinite(r[key]) and r[key] > 0, (r["name"], key, r[key])
        assert r["ratio_to_brax"] is None  # no Brax row in this run
    assert rows["ceiling"]["ratio_to_ceiling"] == 1.0
    for name in ("ceiling+corruption", "ppo", "bi"):
        ratio = rows[name]["ratio_to_ceiling"]
        assert ratio == pytest.approx(rows[name]["steps_per_s"] / rows["ceiling"]["steps_per_s"]), name
    assert rows["ppo"]["finite"] and rows["bi"]["finite"]
    # one update of the tiny layout: 256 env steps; the filter re-runs them once per epoch (4)
    assert rows["ppo"]["env_steps"] == 256 and rows["bi_filter_update"]["env_steps"] == 4 * 256


def test_bi_reports_its_filter_share(result):
    (bi,) = [r for r in result["rows"] if r["name"] == "bi"]
    assert 0 < bi["filter_share"] and math.isfinite(bi["filter_share"])
    assert bi["filter_share_ref"] == "ppo" and bi["filter_share_vs_ref"] < 1


def test_compile_probe_names_a_bad_override_before_compiling():
    from benchmarks import compile_probe
    from bippo_jax.config import ConfigError

    with pytest.raises(ConfigError, match="kalman_update='qr' is unknown"):
        compile_probe.main(["--tiny", "--methods", "zero,bi:kalman_update=qr"])
