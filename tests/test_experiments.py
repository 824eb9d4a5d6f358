"""The experiment drivers: suites, device order, reward lookup, the floor, the sweep probe."""

from __future__ import annotations

import argparse
import csv
import json
import os
import re

import numpy as np
import pytest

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


def _row(task, method, eta, sigma, seed, reward, std=0.0, mse=0.1):
    return dict(
        task=task,
        method=method,
        eta=eta,
        sigma=sigma,
        seed=seed,
        reward_mean=reward,
        reward_std=std,
        imputation_mse_mean=mse,
        imputation_mse_std=0.0,
    )


def test_timings_wait_until_no_program_trains_and_go_one_at_a_time(tmp_path):
    """--exclusive-timing: quiet_device lets a timing start only once every worker marked
    as training is done (finished, paused or failed), and only one timing at a time."""
    import threading
    import time

    scratch = str(tmp_path)
    workers.mark_training(["hopper_bi", "hopper_ei"], scratch)
    entered, leave = threading.Event(), threading.Event()

    def timing():
        with workers.quiet_device(scratch, poll_s=0.01):
            entered.set()
            leave.wait(5.0)

    first = threading.Thread(target=timing)
    first.start()
    time.sleep(0.2)
    assert not entered.is_set()  # both still train
    workers.done_training("hopper_bi", scratch)
    time.sleep(0.2)
    assert not entered.is_set()  # hopper_ei still trains
    workers.done_training("hopper_ei", scratch)
    assert entered.wait(2.0)
    workers.done_training("hopper_ei", scratch)  # again (the worker's finally): no error
    second_entered = threading.Event()

    def second_timing():
        with workers.quiet_device(scratch, poll_s=0.01):
            second_entered.set()

    second = threading.Thread(target=second_timing)
    second.start()
    time.sleep(0.2)
    assert not second_entered.is_set()  # the first timing holds the device
    leave.set()
    first.join(2.0)
    assert second_entered.wait(2.0)
    second.join(2.0)


def test_sweep_settings_and_plan_validate_before_compiling():
    from experiments import sweep

    assert sweep.settings_for("ppo", [0.0, 0.3], [1.0], clean=True) == [(0.0, 0.0)]
    assert sweep.settings_for("bi", [0.0, 0.3], [1.0], clean=True) == [(0.0, 1.0), (0.3, 1.0), (0.0, 0.0)]
    assert sweep.settings_for("fa", [0.0, 0.3], [1.0], clean=True) == [(0.0, 1.0), (0.3, 1.0)]
    with pytest.raises(SystemExit):
        sweep.main(["--tasks", "ant", "--set", "hidden_size=-1", "--out", "/nonexistent/never-created"])
    with pytest.raises(SystemExit):
        sweep.main(["--tasks", "humanoid", "--out", "/nonexistent/never-created"])
    with pytest.raises(SystemExit):
        sweep.main(["--exclusive", "--exclusive-timing", "--out", "/nonexistent/never-created"])
    with pytest.raises(SystemExit):
        sweep.main(["--sampled-episodes", "-1", "--out", "/nonexistent/never-created"])
    for layout in sweep.LAYOUTS:
        for method in ("bi", "dr", "ppo"):
            make_config(sweep.program_overrides(layout, "hopper", method, None, {}))


def test_sweep_only_picks_programs_of_the_grid():
    from experiments import sweep

    parser = argparse.ArgumentParser()
    grid = dict(
        tasks="ant,halfcheetah", methods="bmi,bi", etas="0,0.3", sigmas="1", seeds=1, episodes=1,
        sampled_episodes=0, no_clean=False, layout="tiny", steps=None, set=[], mechanism="mar", test=[],
        select_by="evaluation",
    )  # fmt: skip
    specs = sweep.plan(parser, argparse.Namespace(**grid, only="ant_bmi,halfcheetah_bi"))
    assert [s["name"] for s in specs] == ["ant_bmi", "halfcheetah_bi"]
    assert "select_by" not in specs[0]  # the default: specs (and saved states) as before the option
    by_training = sweep.plan(parser, argparse.Namespace(**grid | dict(select_by="training"), only="ant_bmi"))
    assert by_training[0]["select_by"] == "training"
    assert specs[1]["overrides"]["env"] == "halfcheetah" and specs[1]["overrides"]["method"] == "bi"
    assert len(sweep.plan(parser, argparse.Namespace(**grid, only=None))) == 4
    for bad in ("ant_ppo", "hopper_bi", ""):
        with pytest.raises(SystemExit):
            sweep.plan(parser, argparse.Namespace(**grid, only=bad))


def test_the_paper_layout_unrolls_the_lstm_loop_on_a_gpu_only_and_yields_to_set():
    from experiments import sweep

    overrides = sweep.program_overrides("paper", "hopper", "dr", None, {})
    per_backend = sweep.backend_overrides("paper", overrides)
    assert per_backend == {"gpu": {"lstm_unroll": 32}}
    assert make_config(sweep.on_backend(overrides, per_backend, "gpu")).lstm_unroll == 32
    assert make_config(sweep.on_backend(overrides, per_backend, "cpu")).lstm_unroll == 1
    # a --set names the key: the layout leaves it alone on every backend
    chosen = sweep.program_overrides("paper", "hopper", "dr", None, {"lstm_unroll": 4})
    assert sweep.backend_overrides("paper", chosen) == {}
    assert sweep.backend_overrides("gpu", overrides) == {}
    # the spec carries it beside the overrides, so the grid's identity (its overrides) is the
    # same on every backend
    parser = argparse.ArgumentParser()
    grid = dict(
        tasks="hopper", methods="dr", etas="0.3", sigmas="1", seeds=1, episodes=1, sampled_episodes=0,
        no_clean=True, layout="paper", steps=None, set=[], mechanism="mar", test=[], select_by="evaluation",
        only=None,
    )  # fmt: skip
    (spec,) = sweep.plan(parser, argparse.Namespace(**grid))
    assert spec["per_backend"] == {"gpu": {"lstm_unroll": 32}} and "lstm_unroll" not in spec["overrides"]
    (spec,) = sweep.plan(parser, argparse.Namespace(**grid | dict(set=["lstm_unroll=1"])))
    assert "per_backend" not in spec and make_config(spec["overrides"]).lstm_unroll == 1


def test_a_task_override_changes_its_task_only_and_yields_to_set():
    from experiments import report, sweep

    swimmer = sweep.program_overrides("gpu", "swimmer", "bi", None, {})
    assert swimmer["learning_rate"] == 1e-4 and swimmer["num_envs"] == sweep.LAYOUTS["gpu"]["num_envs"]
    assert make_config(swimmer).learning_rate == 1e-4
    assert make_config(sweep.program_overrides("gpu", "hopper", "bi", None, {})).learning_rate == 3e-4
    assert sweep.program_overrides("gpu", "swimmer", "ppo", None, {"learning_rate": 3e-4})["learning_rate"] == 3e-4
    assert "learning_rate" not in sweep.program_overrides("tiny", "swimmer", "bi", None, {})
    # the paper layout: Reacher's episodes are Gym's 50 steps, every other task's the layout's 1000
    assert make_config(sweep.program_overrides("paper", "reacher", "ppo", None, {})).episode_length == 50
    assert make_config(sweep.program_overrides("paper", "hopper", "ppo", None, {})).episode_length == 1000
    # the report names each task's rate where they differ
    configs = [{"config": {"env": task, "learning_rate": lr}} for task, lr in (("hopper", 3e-4), ("swimmer", 1e-4))]
    assert report._learning_rates(configs) == "hopper 0.0003, swimmer 0.0001"
    assert report._learning_rates(configs[:1] * 2) == "0.0003"


def test_training_curve_starts_once_an_episode_has_ended():
    from experiments.sweep import training_curve

    returns = [0.0, 0.0, 0.0, 12.0, 12.0, 15.0]  # carried: 0 until the first episode ends
    ended = [0, 0, 0, 3, 0, 2]
    assert training_curve(returns, ended, steps_per_update=100, every=2) == [(400, 12.0), (600, 15.0)]
    assert training_curve(returns, [0] * 6, steps_per_update=100, every=2) == []


def test_pooled_mean_and_std_are_those_of_all_episodes():
    from experiments import report

    episodes = [np.array([1.0, 3.0]), np.array([5.0, 9.0])]  # two seeds' executed episodes
    rows = [dict(m=e.mean(), s=e.std()) for e in episodes]
    mean, std = report.pooled(rows, "m", "s")
    assert mean == pytest.approx(np.concatenate(episodes).mean())
    assert std == pytest.approx(np.concatenate(episodes).std())


def test_table1_takes_the_seed_mean_curve_and_the_first_step_over_the_threshold():
    from experiments import report

    curves = [
        dict(task="hopper", method="bi", eta=0.0, sigma=0.0, seed=s, env_steps=step, eval_reward=r)
        for s, rewards in enumerate([(1000, 2100, 1900), (1200, 1700, 2300)])
        for step, r in zip((100, 200, 300), rewards, strict=True)
    ]  # seed means 1100, 1900, 2100: over Hopper's 2000 first at 300
    noise = dict(task="hopper", method="bi", eta=0.3, sigma=1.0, seed=0, env_steps=100, eval_reward=5000.0)
    train = [
        dict(task="hopper", method="bi", eta=0.0, sigma=0.0, seed=s, env_steps=step, train_return=r)
        for s, rewards in enumerate([(1900, 2050), (2000, 2000)])
        for step, r in zip((16, 32), rewards, strict=True)
    ]  # seed means 1950, 2025: the training return reaches 2000 at step 32
    (entry,) = report.table1([dict(task="hopper")], curves + [noise], train)
    assert entry["train_steps_to_threshold"] == 32
    assert entry["max_reward"] == pytest.approx(2100.0) and entry["steps_to_threshold"] == 300
    assert entry["threshold"] == 2000 and entry["paper_max_reward"] == 3828
    # seeds' best evaluations 2100 and 2300: median 2200
    assert entry["median_best"] == pytest.approx(2200.0)
    assert entry["median_best_low"] == pytest.approx(2100.0) and entry["median_best_high"] == pytest.approx(2300.0)
    (never,) = report.table1([dict(task="hopper")], [dict(curves[0], eval_reward=10.0)])
    assert never["steps_to_threshold"] == float("inf")


def test_orderings_give_each_claim_a_seed_bootstrap_interval_over_corrupted_settings_only():
    from experiments import report, stats

    rewards = dict(bi=(50.0, 52.0, 54.0), fa=(60.0, 61.0, 62.0), bmi=(40.0, 58.0, 45.0))
    mse = dict(bi=0.01, fa=0.05, bmi=0.1)
    rows = [
        _row("ant", method, eta, 1.0, seed, r + (eta == 0.3), mse=mse[method])
        for method, per_seed in rewards.items()
        for seed, r in enumerate(per_seed)
        for eta in (0.1, 0.3)
    ]
    rows.append(_row("ant", "bi", 0.0, 0.0, 0, 0.0))  # clean: not part of the comparison
    found = {o["claim"]: o for o in report.orderings(rows)}
    assert set(found) == {"bi > fa", "bi > bmi", "bmi > fa", "bi < fa"}
    assert found["bi > fa"]["verdict"] == "fails" and found["bi > fa"]["difference"] == pytest.approx(52.0 - 61.0)
    assert found["bi > bmi"]["verdict"] == "undecided"  # bmi's seeds straddle bi's
    assert found["bi > bmi"]["difference"] == pytest.approx(52.0 - 143.0 / 3)
    expected = stats.difference([50.5, 52.5, 54.5], [40.5, 58.5, 45.5])
    assert (found["bi > bmi"]["ci_low"], found["bi > bmi"]["ci_high"]) == pytest.approx(expected[1:3])
    assert found["bi > bmi"]["rank_p"] == pytest.approx(stats.rank_test([50.5, 52.5, 54.5], [40.5, 58.5, 45.5]))
    assert found["bi > fa"]["rank_p"] == pytest.approx(0.1)  # every fa seed above every bi seed: 2/C(6,3)
    mse_claim = found["bi < fa"]  # imputation MSE: lower is better
    assert mse_claim["metric"] == "imputation_mse" and mse_claim["verdict"] == "holds"
    assert mse_claim["difference"] == pytest.approx(0.01 - 0.05) and mse_claim["ci_high"] < 0


def _write_program(folder, task: str, method: str, rows: list[dict], timing: dict | None = None) -> None:
    """A program's result JSON as a sweep worker writes it, with made-up timings."""
    program = dict(
        name=f"{task}_{method}",
        task=task,
        method=method,
        num_runs=len(rows),
        compile_s=1.0,
        run_s=2.0,
        steps_per_s_total=10.0,
        steps_per_run=1000,
        config=make_config({}).to_dict(),
        execution=dict(task=task, method=method, eta=0.3, sigma=1.0) | (timing or {}),
        rows=rows,
        curves=[],
    )
    (folder / f"{task}_{method}.json").write_text(json.dumps(program))


def test_report_loads_gzipped_programs_once(tmp_path):
    """Results folders keep programs as <name>.json.gz; a folder holding both forms of one
    program (a sweep's fresh output beside its gzip) counts it once, from the plain file."""
    import gzip

    from experiments import compare, report

    rows = [_row("hopper", m, 0.3, 1.0, 0, r) for m, r in (("bi", 30.0), ("fa", 20.0))]
    for method in ("bi", "fa"):
        _write_program(tmp_path, "hopper", method, [r for r in rows if r["method"] == method])
    plain = (tmp_path / "hopper_bi.json").read_text()
    with gzip.open(tmp_path / "hopper_bi.json.gz", "wt") as f:
        f.write(plain.replace("30.0", "31.0"))  # a different gzipped copy: the plain one wins
    assert [p["rows"][0]["reward_mean"] for p in report.load(str(tmp_path))[1]] == [30.0, 20.0]
    (tmp_path / "hopper_bi.json").unlink()
    assert [p["method"] for p in report.load(str(tmp_path))[1]] == ["bi", "fa"]
    assert compare.load_program(str(tmp_path / "hopper_bi.json.gz"))["rows"][0]["reward_mean"] == 31.0


def test_report_gzips_the_curves_the_same_bytes_each_time_and_a_json_path_reads_its_gzip(tmp_path):
    """The evaluation and training curves come out as deterministic gzipped CSVs (a redraw
    from the same programs is byte-equal; a plain ``curves.csv`` of an older report is
    replaced), and a command naming ``hopper_bi.json`` reads ``hopper_bi.json.gz``."""
    import csv
    import gzip
    import io
    import subprocess

    from experiments import compare, report

    rows = [_row("hopper", "bi", 0.3, 1.0, 0, 30.0)]
    _write_program(tmp_path, "hopper", "bi", rows)
    program = json.loads((tmp_path / "hopper_bi.json").read_text())
    program["curves"] = [
        dict(task="hopper", method="bi", eta=0.3, sigma=1.0, seed=0, env_steps=n, eval_reward=n / 10)
        for n in (100, 200)
    ]
    (tmp_path / "hopper_bi.json").write_text(json.dumps(program))
    (tmp_path / "curves.csv").write_text("stale\n")
    report.write_all(str(tmp_path))
    assert not (tmp_path / "curves.csv").exists()
    first = (tmp_path / "curves.csv.gz").read_bytes()
    with gzip.open(tmp_path / "curves.csv.gz", "rt", newline="") as f:
        assert [(r["env_steps"], r["eval_reward"]) for r in csv.DictReader(f)] == [("100", "10.0"), ("200", "20.0")]
    report.write_all(str(tmp_path))
    assert (tmp_path / "curves.csv.gz").read_bytes() == first
    # the same text through the gzip tool reads the same
    unpacked = subprocess.run(["gzip", "-dc", str(tmp_path / "curves.csv.gz")], capture_output=True, check=True).stdout
    assert list(csv.DictReader(io.StringIO(unpacked.decode())))[0]["eval_reward"] == "10.0"
    subprocess.run(["gzip", "-9", "-n", str(tmp_path / "hopper_bi.json")], check=True)
    assert compare.load_program(str(tmp_path / "hopper_bi.json"))["rows"][0]["reward_mean"] == 30.0
    assert report.stored_path(str(tmp_path / "absent.json")) == str(tmp_path / "absent.json")


def test_report_writes_tables_and_figures_from_program_results(tmp_path):
    from experiments import report

    rows = [_row("hopper", m, e, s, 0, r) for m, r in (("bi", 30.0), ("fa", 20.0)) for e in (0.0, 0.3) for s in (1.0,)]
    for method in ("bi", "fa"):
        timing = dict(episode_s=0.5, model_s=0.1) if method == "bi" else {}  # fa: cut before its timing
        _write_program(tmp_path, "hopper", method, [r for r in rows if r["method"] == method], timing)
    (tmp_path / "hopper_bi.prior_conditioning.json").write_text("[]")  # another tool's JSON: skipped
    report.write_all(str(tmp_path))
    for name in ("runs.csv", "claims.csv", "execution.csv", "fig2_hopper.png", "figB1_hopper.png", "report.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    text = (tmp_path / "report.md").read_text()
    # one seed a method: the interval is the point itself
    assert "| hopper | bi > fa | reward | 30 | 20 | 1/1 | +10 [+10, +10] | holds | 1 |" in text
    claims = (tmp_path / "claims.csv").read_text().splitlines()
    assert claims[0] == "task,claim,metric,difference,ci_low,ci_high,verdict,rank_p"
    assert "hopper,bi > fa,reward,10.0,10.0,10.0,holds,1.0" in claims
    assert "| hopper | bi | 0.3 | 1 | 0.500 | 0.100 |" in text and "| hopper | fa | 0.3 | 1 | — (not measured)" in text
    assert "NOT FINITE" not in text
    assert not (tmp_path / "figB1_sampled_hopper.png").exists()  # no --sampled-episodes


def test_report_draws_the_sampled_imputation_figure_where_a_program_has_sampled_episodes(tmp_path):
    """Programs run with ``--sampled-episodes`` carry ``sampled_*`` columns; one run
    without them (an older program in the same folder) leaves its cells empty."""
    import csv

    from experiments import report

    sampled = dict(sampled_imputation_mse_mean=0.5, sampled_imputation_mse_std=0.1)
    bi = [_row("hopper", "bi", e, 1.0, 0, 30.0) | sampled for e in (0.0, 0.3)]
    _write_program(tmp_path, "hopper", "bi", bi)
    _write_program(tmp_path, "hopper", "fa", [_row("hopper", "fa", e, 1.0, 0, 20.0) for e in (0.0, 0.3)])
    report.write_all(str(tmp_path))
    assert (tmp_path / "figB1_sampled_hopper.png").stat().st_size > 0
    assert "figB1_sampled_hopper.png" in (tmp_path / "report.md").read_text()
    with open(tmp_path / "runs.csv") as f:
        cells = {(r["method"], r["eta"]): r["sampled_imputation_mse_mean"] for r in csv.DictReader(f)}
    assert cells[("bi", "0.3")] == "0.5" and cells[("fa", "0.3")] == ""


def test_a_run_with_a_nan_belief_likelihood_is_not_finite_and_the_report_says_so(tmp_path):
    from experiments import report, sweep

    calibrated = dict(belief_nll=-1.5, belief_nll_median=-2.0, belief_coverage=0.9, belief_nll_invalid=0.01)
    no_belief = dict(belief_nll=np.nan, belief_nll_median=np.nan, belief_coverage=np.nan, belief_nll_invalid=np.nan)
    returns = np.array([10.0, 20.0])
    assert sweep.run_is_finite(returns, _row("hopper", "bi", 0.3, 1.0, 0, 30.0) | calibrated)
    assert sweep.run_is_finite(returns, _row("hopper", "ei", 0.3, 1.0, 0, 30.0) | no_belief)
    nan_nll = _row("hopper", "bi", 0.3, 1.0, 1, 30.0) | calibrated | dict(belief_nll=np.nan)
    assert not sweep.run_is_finite(returns, nan_nll)
    assert not sweep.run_is_finite(np.array([10.0, np.nan]), _row("hopper", "ei", 0.3, 1.0, 0, 30.0) | no_belief)
    # the sampled-action episodes' columns count where the run has them
    sampled = {f"sampled_{k}": v for k, v in (calibrated | dict(reward_mean=5.0, imputation_mse_mean=0.1)).items()}
    assert sweep.run_is_finite(returns, _row("hopper", "bi", 0.3, 1.0, 0, 30.0) | calibrated | sampled)
    for key in ("sampled_reward_mean", "sampled_belief_nll"):
        bad = _row("hopper", "bi", 0.3, 1.0, 0, 30.0) | calibrated | sampled | {key: np.nan}
        assert not sweep.run_is_finite(returns, bad), key
    rows = [_row("hopper", "bi", 0.3, 1.0, 0, 30.0) | calibrated | dict(finite=True), nan_nll | dict(finite=False)]
    _write_program(tmp_path, "hopper", "bi", rows)
    report.write_all(str(tmp_path))
    assert "hopper_bi                          NOT FINITE: 1 of 2 runs" in (tmp_path / "report.md").read_text()


def test_floor_counts_the_first_episode_and_noise_shortens_it():
    """Inverted pendulum pays 1 per step alive: the zero action keeps the pole up for the
    whole (short) episode, and noise tips it over sooner; steps after an env's first episode
    (it auto-resets) add nothing."""
    import jax
    import jax.numpy as jnp

    from bippo_jax import envs
    from experiments import floor

    env = envs.make_env("inverted_pendulum", "spring", episode_length=30)
    run = jax.jit(lambda std: floor.noise_returns(env, jax.random.PRNGKey(0), std, 16, 60))
    still_total, still_length = run(jnp.float32(0.0))
    noisy_total, noisy_length = run(jnp.float32(1.0))
    np.testing.assert_allclose(still_total, 30.0)  # one 30-step episode, not the 60 steps run
    np.testing.assert_allclose(still_length, 30.0)
    np.testing.assert_allclose(noisy_total, noisy_length)
    assert float(noisy_length.mean()) < 30.0


def test_floor_rejects_bad_arguments_by_name():
    from experiments import floor

    for argv, name in (
        (["--stds", "0,-1"], "--stds"),
        (["--env", "cartpole"], "--env"),
        (["--num-envs", "0"], "--num-envs"),
        (["--backend", "warp"], "--backend"),
    ):
        with pytest.raises(SystemExit, match=name):
            floor.parse_args(argv)


def test_sweep_probe_rejects_bad_arguments_by_name(capsys):
    from experiments import sweep_probe

    for argv, name in (
        (["--task", "cartpole"], "--task"),
        (["--seeds", "1,0"], "--seeds"),
        (["--episodes", "0"], "--episodes"),
        (["--etas", "0,x"], "--etas"),
    ):
        with pytest.raises(SystemExit):
            sweep_probe.parse_args(argv)
        assert name in capsys.readouterr().err
    assert sweep_probe.main(["--tiny", "--method", "nope"]) == 2  # before anything compiles
    assert "method" in capsys.readouterr().err
    assert sweep_probe.main(["--tiny", "--set", "hidden_size=-1"]) == 2  # a --set value, named
    assert "hidden_size=-1" in capsys.readouterr().err
    assert sweep_probe.main(["--tiny", "--set", "hidden_size"]) == 2
    assert "key=value" in capsys.readouterr().err


def test_sweep_probe_predicts_a_program_from_its_timed_parts():
    from experiments import sweep_probe
    from experiments.sweep import CLEAN, program_overrides, settings_for

    # The probe's arithmetic, not the physics: the cheapest env step to compile (4 programs here).
    overrides = program_overrides("tiny", "inverted_pendulum", "bi", None, {"backend": "spring"})
    settings = settings_for("bi", [0.0, 0.3], [1.0], clean=True)
    assert settings == [(0.0, 1.0), (0.3, 1.0), CLEAN]
    r = sweep_probe.probe(overrides, settings, num_seeds=1, updates=1, episodes=2)
    config = make_config(overrides)
    assert r["num_runs"] == 3 and r["num_updates"] == config.num_updates
    assert 1 <= r["eval_steps"] <= config.episode_length and 1 <= r["execute_steps"] <= config.episode_length
    p = r["predicted_s"]
    assert p["train"] == pytest.approx(config.num_updates * r["train_s"])
    assert p["evaluate"] == pytest.approx(r["num_evals"] * r["eval_s"] * config.episode_length / r["eval_steps"])
    assert p["total"] == pytest.approx(p["train"] + p["evaluate"] + p["execute"]) and p["total"] > 0


def test_clean_curve_figure_draws_table1_methods_and_skips_a_task_without_them(tmp_path):
    from experiments import report

    curves = [
        dict(task="swimmer", method="ppo", eta=0.0, sigma=0.0, seed=s, env_steps=step, eval_reward=10.0 * s + step)
        for s in range(2)
        for step in (100, 200)
    ]
    assert report.clean_curve_figure(curves, "swimmer", str(tmp_path / "clean.png"))
    assert (tmp_path / "clean.png").stat().st_size > 0
    assert not report.clean_curve_figure(curves, "hopper", str(tmp_path / "none.png"))


def _test_row(method, seed, mechanism, eta, length, reward, mse):
    return (
        dict(task="hopper", method=method, eta=0.3, sigma=1.0, seed=seed, train_mechanism="mcar")
        | dict(test_mechanism=mechanism, test_eta=eta, test_sigma=1.0, test_burst_length=length)
        | dict(reward_mean=reward, imputation_mse_mean=mse)
    )


def test_mismatch_claims_compare_bi_per_test_setting_and_its_drop_with_burst_length(tmp_path):
    import csv

    from experiments import mismatch, report

    # bi: 100, 90 at L = 1, 100 (a drop of 10 each seed); fa: 100, 40 (a drop of 60): fa falls 50 more
    rewards = {("bi", 1.0): 100.0, ("bi", 100.0): 90.0, ("fa", 1.0): 100.0, ("fa", 100.0): 40.0}
    tests = [
        _test_row(m, seed, "burst", 0.3, length, reward + seed, 0.1 if m == "bi" else 0.4)
        for (m, length), reward in rewards.items()
        for seed in (0, 1)
    ]
    tests += [_test_row(m, seed, "dead", 0.1, None, 50.0 + seed, 0.2) for m in ("bi", "fa") for seed in (0, 1)]
    found = {(c["claim"], c["test_mechanism"], c["test_burst_length"], c["metric"]): c for c in mismatch.claims(tests)}
    drop = found[("bi degrades less than fa", "burst", 100.0, "reward drop L=1 to L=100")]
    assert (drop["difference"], drop["ci_low"], drop["ci_high"], drop["verdict"]) == (50.0, 50.0, 50.0, "holds")
    long = found[("bi > fa", "burst", 100.0, "reward")]
    assert long["difference"] == 50.0 and long["verdict"] == "holds"
    assert long["rank_p"] == pytest.approx(1 / 3)  # both bi seeds above both fa seeds: 2 of C(4, 2) splits
    assert found[("bi > fa", "burst", 1.0, "reward")]["verdict"] == "undecided"  # equal: the interval is [0, 0]
    assert found[("bi < fa", "burst", 1.0, "imputation_mse")]["verdict"] == "holds"
    assert found[("bi > fa", "dead", None, "reward")]["difference"] == 0.0
    assert all(c["train_burst_length"] is None for c in found.values())  # trained under mcar
    # trained under bursts of two lengths: their claims stay apart, each naming its length
    burst = [r | dict(train_mechanism="burst", train_burst_length=length) for length in (5.0, 20.0) for r in tests]
    by_length = {
        (c["train_burst_length"], c["claim"], c["test_burst_length"], c["metric"]) for c in mismatch.claims(burst)
    }
    assert (5.0, "bi degrades less than fa", 100.0, "reward drop L=1 to L=100") in by_length
    assert (20.0, "bi degrades less than fa", 100.0, "reward drop L=1 to L=100") in by_length
    # through the report: the CSVs and the figure
    _write_program(tmp_path, "hopper", "bi", [_row("hopper", "bi", 0.3, 1.0, 0, 30.0)])
    program = json.loads((tmp_path / "hopper_bi.json").read_text())
    (tmp_path / "hopper_bi.json").write_text(json.dumps(program | {"tests": tests}))
    report.write_all(str(tmp_path))
    assert (tmp_path / "mismatch_hopper.png").stat().st_size > 0
    with open(tmp_path / "mismatch_claims.csv") as f:
        assert any(r["claim"] == "bi degrades less than fa" and r["verdict"] == "holds" for r in csv.DictReader(f))
    with open(tmp_path / "tests.csv") as f:
        assert len(list(csv.DictReader(f))) == len(tests)


def test_tests_rows_saved_before_the_train_burst_length_column_take_it_from_the_config():
    from experiments import mismatch

    old = _test_row("bi", 0, "burst", 0.3, 5.0, 10.0, 0.1) | dict(train_mechanism="burst")
    new = old | dict(method="dr", train_burst_length=20.0)
    under_bursts = dict(config=dict(mechanism="burst", burst_length=20.0))
    (filled,) = mismatch.program_tests(under_bursts | dict(tests=[old]))
    assert filled["train_burst_length"] == 20.0
    keys = list(filled)
    assert keys.index("train_burst_length") == keys.index("test_mechanism") + 1 and set(keys) - set(old) == {
        "train_burst_length"
    }
    assert mismatch.program_tests(under_bursts | dict(tests=[new])) == [new]  # a newer row as it is
    under_mcar = dict(config=dict(mechanism="mcar", burst_length=20.0), tests=[old | dict(train_mechanism="mcar")])
    assert mismatch.program_tests(under_mcar)[0]["train_burst_length"] is None
    # the old and the new program's rows pool into one training setting
    rows = mismatch.program_tests(under_bursts | dict(tests=[old])) + [new]
    assert len({mismatch._training(r) for r in rows}) == 1


def test_sweep_parses_test_settings_and_refuses_bad_ones_by_name():
    from bippo_jax.config import ConfigError
    from bippo_jax.evaluate import TestSetting
    from experiments import sweep

    tests = sweep.parse_tests(["burst:0.3:1,20", "dead:0.1,0.3"])
    assert tests == [
        TestSetting("burst", 0.3, None, 1.0),
        TestSetting("burst", 0.3, None, 20.0),
        TestSetting("dead", 0.1, None, None),
        TestSetting("dead", 0.3, None, None),
    ]
    for bad, message in (
        ("burst:0.3", "needs a burst length"),
        ("dead:0.3:5", "belongs to mechanism=burst"),
        ("mnar:0.3", "unknown"),
        ("burst:1.2:5", "must lie in [0, 1)"),
        ("burst:0.3:0.5", "burst_length=0.5"),
        ("burst", "expected MECHANISM:ETAS"),
        ("dead:x", "comma-separated numbers"),
    ):
        with pytest.raises(ConfigError, match=re.escape(message)):
            sweep.parse_tests([bad])
    with pytest.raises(SystemExit):
        sweep.main(["--test", "dead:0.3:5", "--out", "/nonexistent/never-created"])


def test_compare_reads_programs_and_tests_each_against_the_first(tmp_path, capsys):
    """``experiments.compare``: one value per seed from each program (clean, one setting, or the
    mean over η > 0), medians with intervals, and each program against the first."""
    from experiments import compare, stats

    def rows(method, clean, corrupted):
        out = [dict(_row("hopper", method, 0.0, 0.0, s, 0.0), best_eval_reward=v) for s, v in enumerate(clean)]
        for eta in (0.1, 0.3):
            out += [
                dict(_row("hopper", method, eta, 1.0, s, 0.0), best_eval_reward=v + eta)
                for s, v in enumerate(corrupted)
            ]
        return out

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _write_program(tmp_path / "a", "hopper", "ppo", rows("ppo", [1.0, 2.0, 3.0], [5.0, 6.0, 7.0]))
    _write_program(tmp_path / "b", "hopper", "ppo", rows("ppo", [4.0, 5.0, 6.0, 7.0], [1.0, 1.0, 1.0]))
    a, b = str(tmp_path / "a" / "hopper_ppo.json"), str(tmp_path / "b")
    result = compare.main([a, b, "--label", "a", "--label", "b", "--threshold", "4", "--out", str(tmp_path / "c.json")])
    assert result["samples"]["a"]["values"] == [1.0, 2.0, 3.0] and result["samples"]["b"]["median"] == 5.5
    assert result["samples"]["b"]["at_or_above_threshold"] == 4
    against = result["against_first"]["b"]
    assert against["difference"] == pytest.approx(5.5 - 2.0) and against["verdict"] == "holds"
    assert against["rank_p"] == pytest.approx(2 / 35)  # every b seed above every a seed: 2 of C(7, 3) splits
    assert json.loads((tmp_path / "c.json").read_text())["against_first"]["b"]["rank_p"] == against["rank_p"]
    assert "Mann–Whitney p = 0.057" in capsys.readouterr().out
    corrupted = compare.main([a, b, "--setting", "corrupted"])
    assert corrupted["samples"][a]["values"] == pytest.approx([5.2, 6.2, 7.2])  # (v + 0.1 + v + 0.3) / 2
    assert compare.main([a, b, "--setting", "0.3,1"])["samples"][b]["values"] == pytest.approx([1.3] * 3)
    assert against["rank_p"] == stats.rank_test([4.0, 5.0, 6.0, 7.0], [1.0, 2.0, 3.0])
    _write_program(tmp_path / "b", "hopper", "bi", rows("bi", [1.0], [1.0]))
    with pytest.raises(SystemExit, match="holds 2 programs"):
        compare.main([a, b])
    with pytest.raises(SystemExit, match="'nope' is not a column"):
        compare.main([a, a, "--label", "x", "--label", "y", "--key", "nope"])
    with pytest.raises(SystemExit):
        compare.main([a, a])  # two programs need two distinct labels


def test_compare_pools_programs_of_disjoint_seeds_and_refuses_a_seed_twice(tmp_path):
    """``A+B`` pools two programs' seeds into one sample (seeds 0–2 and 3–4 of one method)."""
    from experiments import compare

    def rows(seeds, value):
        return [dict(_row("hopper", "bi", 0.0, 0.0, s, 0.0), best_eval_reward=value + s) for s in seeds]

    for name, seeds, value in (("a", range(3), 0.0), ("b", range(3, 5), 0.0), ("c", range(2, 4), 9.0)):
        (tmp_path / name).mkdir()
        _write_program(tmp_path / name, "hopper", "bi", rows(seeds, value))
    a, b, c = (str(tmp_path / name / "hopper_bi.json") for name in "abc")
    result = compare.main([f"{a}+{b}", c, "--label", "ab", "--label", "c"])
    assert result["samples"]["ab"]["values"] == [0.0, 1.0, 2.0, 3.0, 4.0]
    with pytest.raises(SystemExit, match="seed 2 is in both"):
        compare.main([f"{a}+{c}", b, "--label", "ac", "--label", "b"])


def test_a_grid_numbers_its_runs_from_the_configs_seed():
    """``--set seed=5 --seeds 2`` runs seeds 5 and 6 and its rows say so (keys from those seeds)."""
    import jax

    from experiments.sweep import grid_inputs

    grid, (keys, etas, _) = grid_inputs(5, [(0.0, 0.0), (0.3, 1.0)], 2)
    assert grid == [(0.0, 0.0, 5), (0.0, 0.0, 6), (0.3, 1.0, 5), (0.3, 1.0, 6)]
    assert (keys[1] == jax.random.PRNGKey(6)).all() and float(etas[2]) == pytest.approx(0.3)


def test_claims_pool_a_tasks_programs_over_folders_and_count_verdicts_per_claim(tmp_path):
    """``experiments.claims``: one task's programs from two folders give its claims (the same
    verdicts as ``report.orderings`` on all their rows); per claim the tasks where it holds,
    fails, is undecided, the rest not run; a (task, method) given twice is refused."""
    from experiments import claims, report

    def program_rows(task, method, rewards, mse):
        return [_row(task, method, eta, 1.0, s, r, mse=mse) for s, r in enumerate(rewards) for eta in (0.1, 0.3)]

    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    rows = {
        ("hopper", "bi"): program_rows("hopper", "bi", (50.0, 52.0, 54.0), 0.01),
        ("hopper", "fa"): program_rows("hopper", "fa", (10.0, 11.0, 12.0), 0.05),
        ("hopper", "bmi"): program_rows("hopper", "bmi", (5.0, 60.0, 30.0), 0.1),
        ("ant", "bi"): program_rows("ant", "bi", (1.0, 2.0, 3.0), 0.2),
        ("ant", "fa"): program_rows("ant", "fa", (7.0, 8.0, 9.0), 0.1),
    }
    for (task, method), r in rows.items():
        _write_program(first if method == "bi" else second, task, method, r)
    summary = {r["claim"]: r for r in claims.main([str(first), str(second), "--out", str(tmp_path / "out")])}
    assert summary["bi > fa"]["holds"] == ["hopper"] and summary["bi > fa"]["fails"] == ["ant"]
    assert summary["bi > bmi"]["undecided"] == ["hopper"] and "ant" in summary["bi > bmi"]["not run"]
    assert len(summary["bi > ei"]["not run"]) == 8
    assert summary["bi < fa"]["holds"] == ["hopper"] and summary["bi < fa"]["fails"] == ["ant"]
    with open(tmp_path / "out" / "claims.csv") as f:
        written = list(csv.DictReader(f))
    expected = report.orderings([row for r in rows.values() for row in r])
    assert [(w["task"], w["claim"], w["verdict"]) for w in written] == [
        (e["task"], e["claim"], e["verdict"]) for e in expected
    ]
    assert all(w["a_from"] == str(first) for w in written if w["claim"].startswith("bi"))
    assert "| bi > fa | reward | 1 (hopper) | 1 (ant) | 0 | 6 |" in (tmp_path / "out" / "summary.md").read_text()
    assert (tmp_path / "out" / "overview.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="task=hopper method=bi is in both"):
        claims.main([str(first), str(first / "hopper_bi.json")])


def test_table1_pools_columns_over_folders_names_acktr_and_refuses_a_column_twice(tmp_path):
    """``experiments.table1``: a task's clean BI run from one folder and its oracle and ACKTR
    (``ppo`` with ``optimizer=kfac``) from another fill three columns, each with the paper's
    own numbers (ACKTR's, not PPO's), and ``report.table1``'s statistics on that program alone;
    FA (no clean run) is left out; a (task, column) given twice is refused."""
    import gzip

    from experiments import report, table1

    def clean_program(folder, method, best, name=None, optimizer="adam"):
        rows = [_row("hopper", method, 0.0, 0.0, s, b) for s, b in enumerate(best)]
        name = name or f"hopper_{method}"
        curves = [
            dict(task="hopper", method=method, eta=0.0, sigma=0.0, seed=s, env_steps=step, eval_reward=b * frac)
            for s, b in enumerate(best)
            for step, frac in ((100, 0.5), (200, 1.0))
        ]
        program = dict(task="hopper", method=method, config={"optimizer": optimizer}, rows=rows, curves=curves)
        (folder / f"{name}.json.gz").write_bytes(gzip.compress(json.dumps(program).encode()))

    grid, oracle = tmp_path / "grid", tmp_path / "oracle"
    grid.mkdir()
    oracle.mkdir()
    clean_program(grid, "bi", (3000.0, 3500.0, 1000.0))
    fa_rows = [_row("hopper", "fa", 0.3, 1.0, s, 500.0) for s in range(3)]
    _write_program(grid, "hopper", "fa", fa_rows)
    clean_program(oracle, "ppo", (3200.0, 3300.0, 3100.0))
    clean_program(oracle, "ppo", (1800.0, 2200.0, 2600.0), name="hopper_acktr_run", optimizer="kfac")
    entries = table1.main([str(grid), str(oracle), "--out", str(tmp_path / "out")])
    by_column = {e["method"]: e for e in entries}
    assert [e["method"] for e in entries] == ["bi", "ppo", "acktr"]
    assert by_column["acktr"]["paper_max_reward"] == 3309 and by_column["ppo"]["paper_max_reward"] == 3622
    assert by_column["acktr"]["median_best"] == pytest.approx(2200.0)
    assert by_column["acktr"]["max_reward"] == pytest.approx(2200.0)  # the seed-mean curve's maximum
    assert by_column["bi"]["median_best"] == pytest.approx(3000.0) and by_column["bi"]["from"] == str(grid)
    text = (tmp_path / "out" / "table1.md").read_text()
    assert "| hopper | acktr | 3 |" in text and f"- hopper, acktr: `{oracle}`" in text
    with open(tmp_path / "out" / "table1.csv") as f:
        assert [r["method"] for r in csv.DictReader(f)] == ["bi", "ppo", "acktr"]
    assert report.table1_method(dict(method="ppo", config={"optimizer": "kfac"})) == "acktr"
    with pytest.raises(SystemExit, match="task=hopper column=bi is in both"):
        table1.main([str(grid), str(grid / "hopper_bi.json.gz"), "--out", str(tmp_path / "again")])


def test_a_grid_chunk_line_names_the_runs_that_skipped_a_step():
    from experiments.resumable import _skipped_note

    assert _skipped_note({"skipped_steps": np.zeros((4, 61))}) == ""
    skipped = np.zeros((4, 61))
    skipped[3, 10] = 0.01
    assert _skipped_note({"skipped_steps": skipped}) == ", runs 3 skipped a NaN/Inf gradient step"
    assert _skipped_note({}) == ""  # a record saved before the metric
    fallbacks = np.zeros((4, 61))
    fallbacks[1, 3] = 0.5
    assert _skipped_note({"skipped_steps": skipped, "belief_fallbacks": fallbacks}) == (
        ", runs 3 skipped a NaN/Inf gradient step, runs 1 replaced a non-finite belief"
    )


def test_prior_conditioning_spectrum_finds_directions_below_the_update_jitter():
    """``experiments.prior_conditioning.spectrum``: eigenvalues against numpy's on hand-made
    covariances, and the jitter test against ``belief.update_jitter`` (10 ulp of the mean
    variance): a well-conditioned Σ̃ is above it, one with variances 10² and 10⁻⁸ is not."""
    from experiments.prior_conditioning import spectrum

    rotation = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    covs = np.stack([np.eye(3), rotation @ np.diag([1e2, 1.0, 1e-8]) @ rotation.T])
    rows = [spectrum(c[None]) for c in covs]
    assert rows[0] == {"min_eig": 1.0, "max_eig": 1.0, "condition": 1.0, "below_jitter": 0.0}
    np.testing.assert_allclose(rows[1]["min_eig"], 1e-8, rtol=1e-6)
    np.testing.assert_allclose(rows[1]["max_eig"], 1e2, rtol=1e-12)
    assert rows[1]["below_jitter"] == 1.0  # 1e-8 < 10 · 1.19e-7 · (101 / 3)
    assert spectrum(covs)["below_jitter"] == 0.5


def test_the_sweep_names_the_commit_checked_out_when_it_starts(monkeypatch):
    """A commit made while a grid trains does not become the grid's in its summary."""
    from benchmarks import report
    from experiments import sweep

    monkeypatch.setenv("GIT_COMMIT", "")  # records the variable's state, restored after the test
    monkeypatch.delenv("GIT_COMMIT")
    heads = iter(["aaa111", "bbb222"])
    monkeypatch.setattr(report, "_git", lambda *args: next(heads))
    sweep.pin_commit()  # HEAD at the start: aaa111
    assert report.git_commit() == "aaa111"  # a later HEAD (bbb222) is not read
    assert os.environ["GIT_COMMIT"] == "aaa111"


def test_state_carry_unpacks_a_state_once_all_its_parts_came_over_several_calls(tmp_path):
    """experiments/state_carry.sh: a state packed into parts and carried in two calls is
    unpacked only when the second brings the rest, checked against its manifest; a file newer
    than the carried one stays; a part that does not match its checksum stops the unpacking."""
    import shutil
    import subprocess

    script = os.path.join(os.path.dirname(__file__), "..", "experiments", "state_carry.sh")

    def carry(*args):
        return subprocess.run(["bash", script, *map(str, args)], capture_output=True, text=True)

    state = tmp_path / "device_a" / "state_ip"
    (state / "ip_dr").mkdir(parents=True)
    (state / "ip_dr" / "big.bin").write_bytes(np.random.default_rng(0).bytes(5000))
    (state / "ip_dr" / "meta.json").write_text('{"update": 366}')
    packed = tmp_path / "out"
    assert carry("pack", state, packed, 1500).returncode == 0
    parts = sorted(p.name for p in packed.glob("state_ip.tgz.part*"))
    assert len(parts) >= 3 and (packed / "state_ip.tgz.sha256").exists()
    first, second = tmp_path / "call1", tmp_path / "call2"
    first.mkdir(), second.mkdir()
    for i, name in enumerate(parts):
        shutil.copy(packed / name, (first if i < 2 else second) / name)
    shutil.copy(packed / "state_ip.tgz.sha256", first)
    root = tmp_path / "device_b"
    (root / "state_ip" / "ip_dr").mkdir(parents=True)
    (root / "state_ip" / "ip_dr" / "meta.json").write_text('{"update": 427}')  # newer than the carried state

    waiting = carry("unpack", first, root)
    assert waiting.returncode == 0 and f"waiting for state_ip.tgz: 2 of {len(parts)} parts" in waiting.stdout
    assert not (root / "state_ip" / "ip_dr" / "big.bin").exists()
    done = carry("unpack", second, root)
    assert done.returncode == 0 and "unpacked state_ip.tgz" in done.stdout, done.stderr
    assert (root / "state_ip" / "ip_dr" / "big.bin").read_bytes() == (state / "ip_dr" / "big.bin").read_bytes()
    assert (root / "state_ip" / "ip_dr" / "meta.json").read_text() == '{"update": 427}'
    assert "already unpacked state_ip.tgz" in carry("unpack", second, root).stdout

    other = tmp_path / "device_c"
    other.mkdir()
    bad = tmp_path / "bad"
    shutil.copytree(packed, bad)
    (bad / parts[1]).write_bytes(b"not the part")
    broken = carry("unpack", bad, other)
    assert broken.returncode == 2 and "does not match its checksum" in broken.stderr
    assert not (other / "state_ip").exists()
