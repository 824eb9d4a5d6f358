"""The command line: bad input fails fast with a message naming the key; a tiny run writes its folder."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time

import pytest

from bippo_jax.cli import main
from bippo_jax.config import ConfigError, make_config
from tests.wandb_records import history

BAD_INPUTS = [
    (["env=pong"], "env='pong' is unknown; allowed: ant"),
    (["method=sac"], "method='sac' is unknown; allowed: bi"),
    (["colour=blue"], "unknown config key(s) colour"),
    (["eta=1.0"], "eta=1.0: the missing ratio must lie in [0, 1)"),
    (["eta=-0.1"], "eta=-0.1"),
    (["sigma=-1"], "sigma=-1.0: the noise factor must be >= 0"),
    (["num_envs=0"], "num_envs=0: must be a positive integer"),
    (["total_steps=-5"], "total_steps=-5"),
    (["num_envs=2.5"], "num_envs='2.5': expected an integer"),
    (["seq_len=48"], "seq_len=48 does not divide unroll_length=64"),
    (["num_minibatches=3"], "num_minibatches=3 does not divide the 64 sequences"),
    (["mechanism=mnar"], "mechanism='mnar' is unknown; allowed: mcar, mar, burst, dead"),
    (["preset=tpu"], "preset='tpu' is unknown"),
    (["env=swimmer", "backend=mjx"], "backend='mjx' has no swimmer"),
    (["eta"], "argument 'eta' is not of the form key=value"),
    (["share_first_layer=maybe"], "expected a boolean"),
    (["num_devices=2"], "num_devices=2: only 1 cpu device(s) available"),
    (["num_devices=-1"], "num_devices=-1: must be an integer >= 0"),
    (["policy=beta"], "policy='beta' is unknown; allowed: gaussian, tanh_gaussian"),
    (["method=bmi", "num_imputations=0"], "num_imputations=0: must be a positive integer"),
    (["activation=relu"], "activation='relu' is unknown; allowed: tanh, swish"),
    (["kalman_update=qr"], "kalman_update='qr' is unknown; allowed: whitened, joseph, sequential"),
    (["advantage_estimator=vtrace"], "advantage_estimator='vtrace' is unknown; allowed: gae, brax"),
    (["actor_critic_init=xavier"], "actor_critic_init='xavier' is unknown; allowed: orthogonal, lecun_uniform"),
    (["value_layers=0"], "value_layers=0: must be a positive integer"),
    (["advantage_horizon=-1"], "advantage_horizon=-1: must be an integer >= 0"),
    (["advantage_horizon=5"], "advantage_horizon=5 does not divide unroll_length=64"),
    (["value_hidden_size=-1"], "value_hidden_size=-1: must be an integer >= 0"),
    (["model_hidden_size=128"], "model_hidden_size=128 with share_first_layer=True"),
    # non-finite numbers, where a finite one is needed (inf means "no clipping" for max_grad_norm only)
    (["learning_rate=inf"], "learning_rate=inf: must be a finite number > 0"),
    (["learning_rate=nan"], "learning_rate=nan: must be a finite number > 0"),
    (["init_log_std=nan"], "init_log_std=nan: must be a finite number"),
    (["sigma=inf"], "sigma=inf: must be a finite number >= 0"),
    (["gamma=nan"], "gamma=nan: must be a finite number in [0, 1]"),
    (["max_grad_norm=nan"], "max_grad_norm=nan: must be a number > 0 (inf = no clipping)"),
    (["burst_length=inf", "mechanism=burst"], "burst_length=inf: must be a finite number >= 1"),
    # the same key twice, an empty value
    (["eta=0.1", "eta=0.2"], "eta given twice (eta=0.1 and eta=0.2); give it once"),
    (["seed="], "seed= has no value"),
    (["out_dir= "], "out_dir= has no value"),
]


def test_a_run_that_cannot_fit_in_memory_is_refused_before_compiling(tmp_path, capsys):
    start = time.perf_counter()
    args = ["backend=spring", "num_envs=4194304", "unroll_length=64", "seq_len=64", "num_minibatches=64"]
    assert main([*args, f"out_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert "the run needs at least" in err and "GiB per device" in err and "lower num_envs=4194304" in err, err
    assert err.count("\n") == 1 and not os.listdir(tmp_path)
    assert time.perf_counter() - start < 60  # traced, not compiled


def test_the_memory_estimate_grows_with_the_envs_the_steps_and_the_seeds():
    from bippo_jax import memory

    base = dict(backend="spring", num_envs=8, unroll_length=16, seq_len=8, num_minibatches=2)
    small = memory.estimate(make_config(base))
    assert 0 < small.state and 0 < small.rollout and small.evaluation == 0
    doubled = memory.estimate(make_config({**base, "num_envs": 16, "unroll_length": 32}))
    assert doubled.rollout == 4 * small.rollout  # envs × steps
    seeds = memory.estimate(make_config({**base, "num_seeds": 3, "eval_every": 1}))
    assert seeds.rollout == 3 * small.rollout and seeds.evaluation > 0
    split = memory.estimate(make_config(base), num_devices=4)
    assert split.rollout == small.rollout // 4 and split.state < small.state
    with pytest.raises(ConfigError, match="the run needs at least"):
        memory.check_fits(make_config(base), limit=small.total - 1)
    assert memory.check_fits(make_config(base), limit=small.total) == small


@pytest.mark.parametrize("args, message", BAD_INPUTS)
def test_bad_input_is_rejected_with_a_message_naming_the_key(args, message, tmp_path, capsys):
    assert main([*args, f"out_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not os.listdir(tmp_path)  # no run folder for a rejected config


@pytest.mark.parametrize("args, message", [BAD_INPUTS[0], BAD_INPUTS[3]])
def test_bad_input_exits_nonzero_before_compiling(args, message, tmp_path):
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "bippo_jax.train", *args, f"out_dir={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    assert time.perf_counter() - start < 60  # nothing was compiled


def test_unwritable_out_dir_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = subprocess.run(
        [sys.executable, "-m", "bippo_jax.train", f"out_dir={blocker}"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2
    assert f"out_dir={str(blocker)!r} is not writable" in result.stderr


def test_make_config_types_and_presets():
    config = make_config({"total_steps": "2e6", "eta": "0.3", "share_first_layer": "false", "preset": "paper"})
    assert config.total_steps == 2_000_000 and config.eta == 0.3 and config.share_first_layer is False
    assert config.update_epochs == 10 and config.num_minibatches == 32  # the paper's PPO settings
    assert config.steps_per_update == 2048
    gpu = make_config({"preset": "gpu"})
    assert gpu.num_envs == 4096 and gpu.steps_per_update == 327_680
    with pytest.raises(ConfigError, match="eta"):
        make_config({"eta": 1.5})


def test_help_lists_every_key():
    result = subprocess.run([sys.executable, "-m", "bippo_jax.train", "help"], capture_output=True, text=True)
    assert result.returncode == 0
    for key in ("env=", "method=", "eta=", "sigma=", "mechanism=", "num_seeds=", "total_steps=", "out_dir="):
        assert key in result.stdout


@pytest.mark.slow  # compiles an MJX program: outside the fast tier
def test_tiny_cli_run_writes_config_metrics_and_params(tmp_path):
    """Run from tmp_path with a relative out_dir, as ``make train`` does (orbax needs absolute paths)."""
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "bippo_jax.train",
            "method=ppo",
            "total_steps=1024",
            "num_envs=8",
            "unroll_length=32",
            "seq_len=32",
            "num_minibatches=2",
            "update_epochs=1",
            "episode_length=50",
            "log_every=1",
            "checkpoint_every=2",
            "out_dir=runs",
            "wandb=bippo-test",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
        env=os.environ | {"WANDB_MODE": "offline", "WANDB_SILENT": "true"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "compiling" in result.stdout and "update     4/4" in result.stdout and "steps/s" in result.stdout
    (run_dir,) = [tmp_path / "runs" / d for d in os.listdir(tmp_path / "runs")]
    assert sorted(os.listdir(run_dir / "checkpoints")) == ["ckpt_000002", "ckpt_000004"]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["method"] == "ppo" and config["num_envs"] == 8
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and float(rows[-1]["env_steps"]) == 1024
    assert (run_dir / "params.msgpack").stat().st_size > 1000
    # W&B (offline, in the run folder) got TensorBoard's scalars: per update at its env step
    (wandb_file,) = (run_dir / "wandb").glob("offline-run-*/run-*.wandb")
    logged = history(str(wandb_file))
    assert [row["_step"] for row in logged] == [int(float(row["env_steps"])) for row in rows]
    for row, csv_row in zip(logged, rows, strict=True):
        assert row["train/value_loss"] == pytest.approx(float(csv_row["value_loss"]), rel=1e-6)


def test_wandb_without_its_package_is_refused_with_the_install_line(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ConfigError, match=r"wandb='my-project'.*not installed: pip install '\.\[wandb\]'"):
        make_config(dict(wandb="my-project"))


def test_the_configuration_page_is_generated_from_the_config_and_current():
    import pathlib

    from bippo_jax import config_docs

    page = (pathlib.Path(__file__).parents[1] / "docs" / "configuration.md").read_text()
    assert page == config_docs.markdown(), "stale: python -m bippo_jax.config_docs > docs/configuration.md"
    assert "| `burst_length` | 1.0 |  |  |  | a finite number >= 1 (1 = a fresh mask every step) |" in page
    assert "| `model_epochs` | 0 |  | 1 for `bi` |" in page


def test_resume_of_a_folder_without_checkpoints_is_a_clear_error(tmp_path, capsys):
    assert main([f"resume={tmp_path}"]) == 2
    assert f"resume={str(tmp_path)!r}: no checkpoint in {tmp_path}/checkpoints" in capsys.readouterr().err
