"""The experiment driver's host logic (no training): suites, device order, reward lookup."""

from __future__ import annotations

from bippo_jax.config import make_config
from experiments import variants, workers


def test_every_suite_run_names_its_method_and_makes_a_valid_config():
    for suite, runs in variants.SUITES.items():
        for name, overrides in runs.items():
            assert "method" in overrides, (suite, name)
            config = make_config({**variants.base_overrides(1_000_000), **overrides})
            assert config.env == "ant" and config.preset == "gpu", (suite, name)
    # The oracle suite really runs the oracle on clean observations.
    for name, overrides in variants.SUITES["ant_ppo"].items():
        assert overrides["method"] == "ppo" and overrides["eta"] == 0.0, name
    methods = variants.SUITES["methods"]
    assert sorted(m["method"] for m in methods.values()) == sorted(
        ("bi", "ppo", "zero", "fa", "bmi", "ei", "dr", "adr")
    )
    assert all(m["eta"] == 0.3 and m["mechanism"] == "mar" for n, m in methods.items() if n != "ppo")


def test_priority_runs_take_the_device_once_compiled(tmp_path):
    scratch = str(tmp_path)
    assert not workers._priority_pending(["bi"], scratch)  # not compiled yet: nobody waits
    (tmp_path / "bi.compiled").touch()
    assert workers._priority_pending(["bi"], scratch)
    with workers.device_turn("bi", ["bi"], scratch):  # a priority run goes at once
        assert (tmp_path / "bi.compiled").exists()
    assert (tmp_path / "bi.done").exists()
    assert not workers._priority_pending(["bi"], scratch)
    with workers.device_turn("fa", ["bi"], scratch):  # bi is done: fa goes too
        pass


def test_reward_at_takes_the_last_evaluation_at_or_before_the_step():
    result = {"eval_steps": [100, 200, 300], "eval_reward": [1.0, 2.0, 3.0]}
    assert variants.reward_at(result, 250) == 2.0
    assert variants.reward_at(result, 300) == 3.0
    assert variants.reward_at(result, 50) != variants.reward_at(result, 50)  # NaN before the first
