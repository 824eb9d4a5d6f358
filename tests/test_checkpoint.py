"""Checkpoints, resume, Ctrl-C, NaN/Inf, corruption, write failures, determinism, load_policy.

Every command-line run here is in-process and uses one tiny BI-PPO config, so they share a
single compiled chunk program (``runner.programs`` caches it per config); the whole-run
comparison with ``make_train`` compiles one program more. All comparisons of runs are
bit for bit: the same compiled chunk program on the same inputs, and the chunked run
against the one-program run of ``make_train`` (same update step, same random stream).
"""

from __future__ import annotations

import errno
import io
import json
import math
import os
import re
import shutil
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bippo_jax
from bippo_jax import checkpoint, runner
from bippo_jax.cli import main
from bippo_jax.config import ConfigError, make_config, resume_config
from bippo_jax.train import make_train
from tests import browser

ARGS = dict(
    method="bi",
    backend="spring",  # run folders and resumes, not the physics: the cheapest env step to compile
    num_envs=4,
    unroll_length=8,
    seq_len=8,
    num_minibatches=1,
    update_epochs=1,
    total_steps=7 * 32,  # 7 updates, in chunks of 2 and a last one of 1 (the same compiled program)
    episode_length=20,
    checkpoint_every=2,
    keep_checkpoints=10,
    log_every=1,
)
NUM_UPDATES = 7


def cli(out_dir, **extra) -> int:
    return main([f"{k}={v}" for k, v in {**ARGS, "out_dir": out_dir, **extra}.items()])


def only_run_dir(out_dir) -> str:
    (name,) = os.listdir(out_dir)
    return os.path.join(out_dir, name)


def read(path) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def copy_truncated(run_dir, dest, keep_update: int) -> str:
    """A copy of ``run_dir`` as a run killed (SIGKILL) after its checkpoint of ``keep_update``."""
    shutil.copytree(run_dir, dest)
    for c in checkpoint.list_checkpoints(dest):
        if c.update > keep_update:
            shutil.rmtree(c.path)
    os.remove(os.path.join(dest, "params.msgpack"))
    os.remove(os.path.join(dest, "summary.json"))
    return str(dest)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    assert cli(out) == 0
    return only_run_dir(out)


@pytest.fixture(scope="module")
def abstract_state():
    config = make_config({k: v for k, v in ARGS.items()})
    program = runner.programs(runner.program_config(config))
    return jax.eval_shape(program.init, jax.random.split(jax.random.PRNGKey(0), 1))


def test_run_folder_holds_checkpoints_sidecars_tensorboard_and_summary(uninterrupted):
    found = checkpoint.list_checkpoints(uninterrupted)
    assert [c.update for c in found] == [2, 4, 6, NUM_UPDATES]
    meta = checkpoint.read_meta(found[-1].path)
    assert meta["update"] == NUM_UPDATES and meta["config"]["num_envs"] == 4 and meta["config"]["checkpoint_every"] == 2
    assert set(meta["sha256"]) >= {"metrics.npz"} and any(p.startswith("state/") for p in meta["sha256"])
    events = [f for f in os.listdir(uninterrupted) if f.startswith("events.out.tfevents")]
    assert events and os.path.getsize(os.path.join(uninterrupted, events[0])) > 1000
    summary = json.loads(read(os.path.join(uninterrupted, "summary.json")))
    assert summary["steps_per_s"] > 0
    assert not any(".tmp-" in name for name in os.listdir(checkpoint.checkpoint_dir(uninterrupted)))


def test_chunked_run_equals_the_one_program_run_to_float_tolerance(uninterrupted, abstract_state):
    """Same update step, same random stream; but two different XLA programs, whose fusions may
    order a reduction differently (grad_norm differed by 1 ulp on the CPU): float tolerance."""
    config = make_config(ARGS)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), 1)
    whole_state, whole_metrics = jax.jit(jax.vmap(make_train(config)))(keys)
    state, metrics, _ = checkpoint.restore(checkpoint.find(uninterrupted).path, abstract_state)
    assert set(metrics) == set(whole_metrics)
    for name, value in whole_metrics.items():
        np.testing.assert_allclose(metrics[name], np.asarray(value), rtol=1e-5, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(state.key, whole_state.key)  # the random stream is the same
    np.testing.assert_array_equal(state.update, whole_state.update)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(whole_state.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_killed_run_resumes_to_the_uninterrupted_result_bit_for_bit(uninterrupted, tmp_path):
    killed = copy_truncated(uninterrupted, tmp_path / "killed", keep_update=2)
    # killed mid-save of update 4: a half-written folder that must be ignored and cleaned up
    os.makedirs(os.path.join(checkpoint.checkpoint_dir(killed), "ckpt_000004.tmp-99999", "state"))
    assert main([f"resume={killed}"]) == 0
    assert read(os.path.join(killed, "metrics.csv")) == read(os.path.join(uninterrupted, "metrics.csv"))
    assert read(os.path.join(killed, "params.msgpack")) == read(os.path.join(uninterrupted, "params.msgpack"))
    assert [c.update for c in checkpoint.list_checkpoints(killed)] == [2, 4, 6, NUM_UPDATES]
    assert not any(".tmp-" in n for n in os.listdir(checkpoint.checkpoint_dir(killed)))


def test_ctrl_c_finishes_the_chunk_saves_it_and_resume_completes_the_run(uninterrupted, tmp_path, monkeypatch, capsys):
    original_wait = runner._Worker.wait
    calls = {"n": 0}

    def wait_with_ctrl_c(self):
        calls["n"] += 1
        if calls["n"] == 3:  # compile, chunk 1..2, then Ctrl-C while 3..4 run
            signal.raise_signal(signal.SIGINT)
        return original_wait(self)

    monkeypatch.setattr(runner._Worker, "wait", wait_with_ctrl_c)
    # Python's own SIGINT handler (KeyboardInterrupt), whatever an imported library installed:
    # in one full-suite run (2026-12-15) the raised SIGINT never became a KeyboardInterrupt.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        status = cli(tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)
    err = capsys.readouterr().err
    assert status == runner.INTERRUPTED, (calls, previous, err[-2000:])
    assert "interrupted: finishing updates 3..4" in err and "stopped at update 4" in err and "resume=" in err
    run_dir = only_run_dir(tmp_path)
    assert [c.update for c in checkpoint.list_checkpoints(run_dir)] == [2, 4]
    monkeypatch.setattr(runner._Worker, "wait", original_wait)
    assert main([f"resume={run_dir}"]) == 0
    assert read(os.path.join(run_dir, "metrics.csv")) == read(os.path.join(uninterrupted, "metrics.csv"))


def test_same_config_and_seed_give_the_same_metrics(uninterrupted, tmp_path):
    assert cli(tmp_path) == 0
    assert read(os.path.join(only_run_dir(tmp_path), "metrics.csv")) == read(os.path.join(uninterrupted, "metrics.csv"))


def _poison_beliefs(state):
    beliefs = state.env.agent_state
    return state._replace(env=state.env._replace(agent_state=beliefs._replace(mean=beliefs.mean * jnp.nan)))


def _poison_value_head(state):
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: x * jnp.inf if "value_head" in jax.tree_util.keystr(path) else x, state.params
    )
    return state._replace(params=params)


def test_a_nan_belief_carried_into_a_rollout_is_replaced_counted_and_the_run_goes_on(
    uninterrupted, abstract_state, tmp_path, capsys
):
    """``belief.finite_or``: BI-PPO's NaN carried beliefs restart the filter from b̃_1, the
    update's ``belief_fallbacks`` says how many steps did, and training finishes."""
    run_dir = copy_truncated(uninterrupted, tmp_path / "nan_belief", keep_update=2)
    (good,) = checkpoint.list_checkpoints(run_dir)
    state, metrics, meta = checkpoint.restore(good.path, abstract_state)
    shutil.rmtree(good.path)
    poisoned = _poison_beliefs(state)
    checkpoint.save(run_dir, poisoned, update=2, score=0.0, config=meta["config"], metrics=metrics, keep=10)
    assert main([f"resume={run_dir}"]) == 0
    assert "non-finite belief was replaced in 1 update(s) from update 3" in capsys.readouterr().err
    _, metrics, _ = checkpoint.restore(checkpoint.find(run_dir).path, abstract_state)
    fallbacks = np.asarray(metrics["belief_fallbacks"]).reshape(-1)
    assert fallbacks[2] > 0 and np.all(fallbacks[3:] == 0)  # each env's first step, once
    assert np.all(np.asarray(metrics["imputer_state_finite"]) == 1.0)


@pytest.mark.parametrize(
    "poison, named",
    [
        (_poison_value_head, "policy_objective"),  # V = Inf: the advantages, so the first loss, are NaN
    ],
)
def test_nan_or_inf_stops_the_run_naming_where_it_first_appeared_and_keeps_the_last_good_checkpoint(
    poison, named, uninterrupted, abstract_state, tmp_path, capsys
):
    run_dir = copy_truncated(uninterrupted, tmp_path / "nan", keep_update=2)
    (good,) = checkpoint.list_checkpoints(run_dir)
    state, metrics, meta = checkpoint.restore(good.path, abstract_state)
    shutil.rmtree(good.path)
    checkpoint.save(run_dir, poison(state), update=2, score=0.0, config=meta["config"], metrics=metrics, keep=10)
    assert main([f"resume={run_dir}"]) == runner.FAILED
    err = capsys.readouterr().err
    assert f"{named} is NaN/Inf first at update 3 (env step 96)" in err, err
    assert "the last good checkpoint is" in err and "ckpt_000002" in err and "Traceback" not in err
    assert [c.update for c in checkpoint.list_checkpoints(run_dir)] == [2]  # the failed state was not saved


def test_corrupted_checkpoint_is_detected_on_resume_and_on_load(uninterrupted, tmp_path, capsys):
    run_dir = str(tmp_path / "corrupt")
    shutil.copytree(uninterrupted, run_dir)
    latest = checkpoint.find(run_dir).path
    state_files = [p for p in checkpoint.read_meta(latest)["sha256"] if p.startswith("state/")]
    target = max(state_files, key=lambda p: os.path.getsize(os.path.join(latest, p)))
    with open(os.path.join(latest, target), "r+b") as f:
        f.seek(os.path.getsize(os.path.join(latest, target)) // 2)
        byte = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([byte[0] ^ 0xFF]))
    assert main([f"resume={run_dir}"]) == 2
    assert f"checkpoint {latest} is corrupted: {target} does not match its sha256" in capsys.readouterr().err
    with pytest.raises(checkpoint.CheckpointError, match="is corrupted"):
        bippo_jax.load_policy(run_dir)
    os.remove(os.path.join(latest, checkpoint.META))
    with pytest.raises(checkpoint.CheckpointError, match="incomplete or corrupted"):
        checkpoint.read_meta(latest)


def test_resume_with_a_different_config_names_the_differing_keys(uninterrupted, capsys):
    assert main([f"resume={uninterrupted}", "learning_rate=0.001", "hidden_size=32", "log_every=3"]) == 2
    err = capsys.readouterr().err
    assert "learning_rate (checkpoint 0.0003, given 0.001)" in err and "hidden_size (checkpoint 64, given 32)" in err
    assert "log_every" not in err.split("; only")[0]  # a host-side key may change


def test_disk_full_while_checkpointing_is_a_clear_error(tmp_path, monkeypatch, capsys):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(checkpoint.np, "savez", full)
    assert cli(tmp_path) == runner.FAILED
    err = capsys.readouterr().err
    assert "cannot write checkpoint" in err and "No space left on device" in err and "Traceback" not in err
    run_dir = only_run_dir(tmp_path)
    assert os.listdir(checkpoint.checkpoint_dir(run_dir)) == []  # nothing half-written stays


def test_load_policy_is_jittable_uses_the_mask_and_carries_the_belief(uninterrupted):
    policy_fn, state = bippo_jax.load_policy(uninterrupted)
    step = jax.jit(policy_fn)
    obs = jnp.array([0.1, -0.2, 0.3, 0.05])
    mask = jnp.array([True, False, True, True])
    action, next_state = step(obs, mask, state)
    assert action.shape == (1,) and bool(jnp.all(jnp.abs(action) <= 1.0))
    assert not bool(next_state.is_first) and np.array_equal(next_state.prev_action, action)
    # the missing entry's value is never read; the observed ones are
    same, _ = step(obs.at[1].set(100.0), mask, state)
    other, _ = step(obs.at[0].set(3.0), mask, state)
    np.testing.assert_array_equal(same, action)
    assert not np.array_equal(other, action)
    # the belief carries over: the same observation after one step gives another belief
    _, later = step(obs, mask, next_state)
    assert not np.allclose(later.imputer.mean, next_state.imputer.mean)
    best_fn, _ = bippo_jax.load_policy(uninterrupted, which="best")
    assert best_fn(obs, mask, state)[0].shape == (1,)


def test_evaluate_cli_executes_a_saved_run_under_test_settings(uninterrupted, tmp_path, capsys):
    from bippo_jax import evaluate

    out = tmp_path / "eval.json"
    args = [uninterrupted, "eta=0,0.6", "sigma=0", "episodes=2", "seed=1", f"out={out}"]
    assert evaluate.main(args) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["eta"], r["sigma"]) for r in rows] == [(0.0, 0.0), (0.6, 0.0)]
    assert all(r["method"] == "bi" and r["train_eta"] == 0.1 and r["episodes"] == 2 for r in rows)
    clean, corrupted = rows
    assert clean["imputation_mse_mean"] < 1e-8 and clean["belief_coverage"] == 1.0  # μ = s when all is seen
    assert corrupted["imputation_mse_mean"] > clean["imputation_mse_mean"]
    assert all(r["episode_s"] > 0 and r["model_s"] > 0 for r in rows)
    assert "| 0.6 | 0 |" in capsys.readouterr().out
    # sampled actions (as in training), the same key: other states, so another imputation error
    # (the spring task rewards every step alike, so the reward cannot tell)
    sampled_out = tmp_path / "sampled.json"
    args = [uninterrupted, "eta=0.6", "sigma=0", "episodes=2", "seed=1", "actions=sampled", "timing=false"]
    assert evaluate.main([*args, f"out={sampled_out}"]) == 0
    (sampled,) = json.loads(sampled_out.read_text())["rows"]
    assert sampled["actions"] == "sampled" and corrupted["actions"] == "mean"
    assert sampled["imputation_mse_mean"] != corrupted["imputation_mse_mean"] and "episode_s" not in sampled


def test_evaluate_cli_renders_one_episode_and_its_belief(uninterrupted, tmp_path, capsys):
    """render=FILE.html: a self-contained page (the episode drawn by MuJoCo's renderer, one
    frame per step, beside the belief plot), the plot alone, and Brax's viewer page with one
    pose per step of the first episode."""
    import base64
    import re
    import zlib

    from PIL import Image

    from bippo_jax import evaluate

    page = tmp_path / "episode.html"
    args = ["eta=0.6", "sigma=0", "episodes=1", "timing=false", f"render={page}", f"out={tmp_path / 'e.json'}"]
    assert evaluate.main([uninterrupted, *args]) == 0
    written = f"wrote {page}, {tmp_path / 'episode'}.png, {tmp_path / 'episode'}_viewer.html"
    assert written in capsys.readouterr().out
    html = page.read_text()
    assert "http://" not in html and "https://" not in html  # nothing to fetch: it draws offline
    gif = base64.b64decode(re.search(r"data:image/gif;base64,([A-Za-z0-9+/=]+)", html).group(1))
    animation = Image.open(io.BytesIO(gif))
    assert animation.n_frames == 20  # the spring run's 20-step episodes, a frame a step
    first = np.asarray(animation.convert("RGB"))
    animation.seek(animation.n_frames - 1)
    last = np.asarray(animation.convert("RGB"))
    assert first.std() > 5 and not np.array_equal(first, last)  # a scene, and it moves
    assert "data:image/png;base64," in html and (tmp_path / "episode.png").stat().st_size > 10_000
    viewer = (tmp_path / "episode_viewer.html").read_text()
    assert "Brax visualizer" in viewer
    # the system and its states, as Brax's viewer reads them (zlib-compressed JSON, base64)
    blob = max(re.findall(r"[A-Za-z0-9+/=]{200,}", viewer), key=len)
    scene = json.loads(zlib.decompress(base64.b64decode(blob)))
    frames = scene["states"]["x"]
    assert len(frames) == 20
    assert {"pos", "rot"} <= set(frames[0]) and frames[0]["pos"] != frames[-1]["pos"]
    assert browser.non_white_fraction(page, tmp_path / "shot.png") > 0.05  # a person sees the page drawn


def test_evaluate_cli_executes_under_other_mechanisms(uninterrupted, tmp_path):
    from bippo_jax import evaluate

    out = tmp_path / "mechanisms.json"
    args = ["mechanism=mcar,burst,dead", "burst_length=1,20", "eta=0.6", "sigma=0", "episodes=2", "timing=false"]
    assert evaluate.main([uninterrupted, *args, f"out={out}"]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["mechanism"], r["burst_length"]) for r in rows] == [
        ("mcar", None),
        ("burst", 1.0),
        ("burst", 20.0),
        ("dead", None),
    ]
    assert all(r["train_mechanism"] == "mcar" for r in rows)
    mcar, burst_1, burst_20, dead = rows
    # burst with L = 1 is MCAR, draw for draw under the same key
    for key in ("reward_mean", "imputation_mse_mean", "belief_nll"):
        assert burst_1[key] == mcar[key]
    assert burst_20["imputation_mse_mean"] != mcar["imputation_mse_mean"] != dead["imputation_mse_mean"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["mechanism=mnar"], "mechanism='mnar' is unknown; allowed: mcar, mar, burst, dead"),
        (["mechanism=burst"], "mechanism=burst: the run trained under mcar; give burst_length="),
        (["burst_length=0.5"], "burst_length=0.5: must be >= 1 (1 = a fresh mask every step)"),
        (["eta=1.0"], "eta=1.0: the missing ratio must lie in [0, 1)"),
        (["sigma=-1"], "sigma=-1.0: the noise factor must be >= 0"),
        (["episodes=0"], "episodes='0': expected an integer >= 1"),
        (["nope=1"], "unknown key(s) nope; allowed: which"),
        (["actions=noisy"], "actions='noisy': allowed: mean, sampled"),
        (["which=99"], "checkpoint '99' not found"),
        (["render=episode.txt"], "render='episode.txt': give a file name ending in .html"),
        (["render=/nonexistent/e.html"], "render='/nonexistent/e.html': the folder '/nonexistent' does not exist"),
    ],
)
def test_evaluate_cli_rejects_bad_input_before_compiling(uninterrupted, args, message, capsys):
    from bippo_jax import evaluate

    assert evaluate.main([uninterrupted, *args]) == 2
    assert message in capsys.readouterr().err


def test_evaluate_cli_needs_a_run_folder(tmp_path, capsys):
    from bippo_jax import evaluate

    assert evaluate.main([str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert evaluate.main([str(tmp_path)]) == 2
    assert "no checkpoint" in capsys.readouterr().err


# ---- host-side pieces without a compiled program ---------------------------------


def test_save_prunes_to_the_latest_n_and_the_best(tmp_path):
    tree = {"w": jnp.arange(3.0), "empty": jnp.zeros((2, 0))}
    for update, score in [(1, 5.0), (2, 9.0), (3, 1.0), (4, 2.0), (5, math.nan)]:
        checkpoint.save(str(tmp_path), tree, update=update, score=score, config={}, metrics={}, keep=2)
    found = checkpoint.list_checkpoints(str(tmp_path))
    assert [c.update for c in found] == [2, 4, 5]  # the latest two and the best (9.0)
    assert checkpoint.find(str(tmp_path), "best").update == 2
    restored, _, meta = checkpoint.restore(found[-1].path, jax.eval_shape(lambda: tree))
    np.testing.assert_array_equal(restored["w"], tree["w"])
    assert restored["empty"].shape == (2, 0) and meta["score"] is None
    with pytest.raises(checkpoint.CheckpointError, match="not found"):
        checkpoint.find(str(tmp_path), "3")


def test_chunk_sizes_cover_the_remaining_updates():
    assert runner.chunk_sizes(0, 7, 3) == [3, 3, 1]
    assert runner.chunk_sizes(4, 7, 3) == [3]
    assert runner.chunk_sizes(2, 7, 0) == [5]
    assert runner.chunk_sizes(7, 7, 3) == []


def test_resume_config_allows_host_keys_and_a_longer_run_only():
    saved = make_config(ARGS).to_dict()
    longer = resume_config(saved, {"total_steps": "384", "checkpoint_every": "4"})
    assert longer.num_updates == 12 and longer.checkpoint_every == 4
    with pytest.raises(ConfigError, match=r"in eta \(checkpoint 0.1, given 0.2\), seed \(checkpoint 0, given 1\)"):
        resume_config(saved, {"seed": "1", "eta": "0.2"})


def test_load_policy_serves_any_method_bmi_draws_from_the_carried_key(tmp_path):
    """A checkpoint of an untrained BMI run (no training compile needed): the policy threads
    its PRNG key into the step, so BMI's imputations of a missing entry follow the key."""
    config = make_config({**ARGS, "method": "bmi", "policy": "tanh_gaussian", "num_imputations": 3})
    program = runner.programs(runner.program_config(config))
    keys = jax.random.split(jax.random.PRNGKey(config.seed), 1)
    # initial parameters in an otherwise zero state: tracing init is cheap, compiling it (MJX) is not
    zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(program.init, keys))
    state = zeros._replace(params=jax.jit(jax.vmap(program.agent.init))(keys))
    metrics = {"episode_return": np.zeros((1, 1))}
    checkpoint.save(str(tmp_path), state, update=1, score=0.0, config=config.to_dict(), metrics=metrics, keep=1)
    policy_fn, initial = bippo_jax.load_policy(str(tmp_path))
    step = jax.jit(policy_fn)
    obs, mask = jnp.array([0.1, -0.2, 0.3, 0.05]), jnp.array([True, False, True, True])
    action, next_state = step(obs, mask, initial)
    assert action.shape == (1,) and bool(jnp.all(jnp.abs(action) < 1.0))  # tanh-squashed
    assert not np.array_equal(next_state.key, initial.key)
    other, _ = step(obs, mask, initial._replace(key=jax.random.PRNGKey(1)))
    assert not np.array_equal(other, action)  # another draw of the missing entry
    np.testing.assert_array_equal(step(obs, mask, initial)[0], action)  # deterministic given the key


def _listing(root) -> dict[str, bytes]:
    """Every file under ``root`` with its bytes: what 'nothing overwritten' compares."""
    out = {}
    for folder, _, files in os.walk(root):
        for name in files:
            path = os.path.join(folder, name)
            out[os.path.relpath(path, root)] = read(path)
    return out


def _rewrite_meta(checkpoint_path, change) -> None:
    path = os.path.join(checkpoint_path, "meta.json")
    with open(path) as f:
        meta = json.load(f)
    change(meta)
    with open(path, "w") as f:
        json.dump(meta, f)


@pytest.mark.parametrize(
    "damage, message",
    [
        ("truncated_meta", "meta.json is unreadable"),
        ("newer_format", "has format 2; this version of bippo_jax reads format 1 and older"),
        ("newer_config", "the saved config has key(s) sensor_model that this version of bippo_jax does not know"),
        ("no_checkpoint", "no checkpoint in"),
    ],
)
def test_a_damaged_or_foreign_run_folder_is_refused_naming_the_problem_and_left_as_it_was(
    uninterrupted, tmp_path, capsys, damage, message
):
    run_dir = copy_truncated(uninterrupted, tmp_path / "run", keep_update=4)
    latest = checkpoint.find(run_dir).path
    if damage == "truncated_meta":
        meta = os.path.join(latest, "meta.json")
        text = read(meta)
        with open(meta, "wb") as f:
            f.write(text[: len(text) // 2])
    elif damage == "newer_format":
        _rewrite_meta(latest, lambda m: m.update(format=2))
    elif damage == "newer_config":
        _rewrite_meta(latest, lambda m: m["config"].update(sensor_model="kalman"))
    else:
        shutil.rmtree(checkpoint.checkpoint_dir(run_dir))
    before = _listing(run_dir)
    assert main([f"resume={run_dir}"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    if damage == "truncated_meta":  # the way out: the checkpoint before it
        assert "aside to resume from update 2" in err
    assert _listing(run_dir) == before
    if damage != "no_checkpoint":
        expected = ConfigError if damage == "newer_config" else checkpoint.CheckpointError
        with pytest.raises(expected, match=re.escape(message)):
            bippo_jax.load_policy(run_dir, which="latest")


def test_a_run_of_an_older_version_and_a_metrics_csv_cut_mid_line_resume_to_the_uninterrupted_run(
    uninterrupted, tmp_path
):
    run_dir = copy_truncated(uninterrupted, tmp_path / "run", keep_update=4)
    # written before burst_length existed: the key is absent from its config and takes the default
    _rewrite_meta(checkpoint.find(run_dir).path, lambda m: m["config"].pop("burst_length"))
    # and killed while rewriting metrics.csv: the checkpoint's metrics, not the file, are the record
    csv_path = os.path.join(run_dir, "metrics.csv")
    text = read(csv_path)
    with open(csv_path, "wb") as f:
        f.write(text[: len(text) // 3])
    assert main([f"resume={run_dir}"]) == 0
    assert read(csv_path) == read(os.path.join(uninterrupted, "metrics.csv"))
