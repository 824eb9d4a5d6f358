"""env=playground:<Task>: MuJoCo Playground's DM Control Suite tasks, on the CPU with the
cheapest one (CartpoleBalance, D = 5). Validation before compiling; every method trains;
a killed run resumes bit for bit; evaluate, its rendered page and load_policy work."""

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bippo_jax
from bippo_jax import config as config_module
from bippo_jax import evaluate
from bippo_jax.cli import main
from bippo_jax.config import PLAYGROUND_TASKS, ConfigError, make_config
from bippo_jax.train import make_train

TASK = "playground:CartpoleBalance"
TINY = dict(
    env=TASK,
    num_envs=4,
    unroll_length=8,
    seq_len=8,
    num_minibatches=1,
    update_epochs=1,
    episode_length=20,
    log_every=1,
)
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_the_offline_task_list_is_playgrounds_dm_control_suite():
    from mujoco_playground import registry

    assert PLAYGROUND_TASKS == tuple(registry.dm_control_suite.ALL_ENVS)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"env": "playground:Cartpole"}, "is not one of MuJoCo Playground's DM Control Suite tasks.*CartpoleBalance"),
        ({"env": "playground:Go1JoystickFlatTerrain"}, "download their assets"),
        ({"env": TASK, "backend": "mjx"}, "backend='mjx' applies to Brax's tasks only.*leave backend out"),
        ({"env": TASK, "kinematic_reset": False}, "kinematic_reset=False applies to Brax's tasks only"),
    ],
)
def test_bad_playground_input_is_refused_before_compiling(overrides, message):
    with pytest.raises(ConfigError, match=message):
        make_config(overrides)


def test_a_missing_extra_says_how_to_install_it(monkeypatch):
    real = config_module.installed
    monkeypatch.setattr(config_module, "installed", lambda m: m != "mujoco_playground" and real(m))
    with pytest.raises(ConfigError, match=r"needs MuJoCo Playground: pip install '\.\[playground\]'"):
        make_config({"env": TASK})


@pytest.mark.parametrize("method", ["ppo", "zero", "fa", "bmi", "ei", "bi", "dr", "adr"])
def test_every_method_trains_on_a_playground_task(method):
    config = make_config({**TINY, "method": method, "eta": 0.3, "total_steps": 2 * 32})
    state, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    assert metrics["episode_return"].shape == (2,)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in metrics.values())
    assert float(metrics["params_finite"][-1]) == 1.0
    if method != "ppo":  # the corruption reaches the agent: about 30% of readings missing
        assert 0.15 < float(metrics["missing_fraction"].mean()) < 0.45


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("playground")
    args = {**TINY, "method": "bi", "eta": 0.3, "total_steps": 4 * 32, "checkpoint_every": 2, "out_dir": out}
    assert main([f"{k}={v}" for k, v in args.items()]) == 0
    (name,) = os.listdir(out)
    assert name.startswith("playground-CartpoleBalance-bi-")  # no ':' in a folder name
    return os.path.join(out, name)


def test_a_killed_run_resumes_bit_for_bit(run_dir, tmp_path):
    from bippo_jax import checkpoint

    killed = tmp_path / "killed"
    shutil.copytree(run_dir, killed)
    for c in checkpoint.list_checkpoints(killed):
        if c.update > 2:
            shutil.rmtree(c.path)
    os.remove(killed / "params.msgpack")
    assert main([f"resume={killed}"]) == 0
    for name in ("metrics.csv", "params.msgpack"):
        assert (killed / name).read_bytes() == open(os.path.join(run_dir, name), "rb").read()


def test_evaluate_renders_and_load_policy_serves_a_playground_run(run_dir, tmp_path, capsys):
    page = tmp_path / "episode.html"
    args = ["eta=0,0.3", "sigma=1", "episodes=2", "timing=false", f"render={page}", f"out={tmp_path / 'e.json'}"]
    assert evaluate.main([run_dir, *args]) == 0
    out = capsys.readouterr().out
    assert f"wrote {page}, {tmp_path / 'episode'}.png" in out and "_viewer.html" not in out  # no Brax viewer
    assert "data:image/gif;base64," in page.read_text()

    policy_fn, state = bippo_jax.load_policy(run_dir)
    action, state = jax.jit(policy_fn)(jnp.zeros(5), jnp.array([True, False, True, True, True]), state)
    assert action.shape == (1,) and np.all(np.abs(np.asarray(action)) <= 1.0)


def reference_args(env, **sizes):
    """``experiments.brax_reference``'s command-line sizes: unset unless given."""
    import types

    names = ("steps", "num_envs", "episode_length", "brax_unroll_length", "brax_batch_size")
    names += ("brax_num_minibatches", "brax_num_evals", "num_eval_envs", "brax_seed")
    return types.SimpleNamespace(env=env, **{n: sizes.get(n) for n in names})


def test_the_reference_takes_playgrounds_published_settings_for_both_trainers():
    """Brax's trainer gets Playground's config for the task; ours the same samples per update,
    minibatches, discount, learning rate, epochs and reward scaling."""
    from mujoco_playground.config import dm_control_suite_params

    from benchmarks.brax_ppo import matching_overrides
    from experiments.brax_reference import brax_settings

    published = dm_control_suite_params.brax_ppo_config("CheetahRun")
    brax = brax_settings(reference_args("playground:CheetahRun"))
    assert {k: brax[k] for k in published} == dict(published.to_dict())
    ours = make_config(matching_overrides("playground:CheetahRun", brax, eval_every=3))
    assert ours.steps_per_update == published.unroll_length * published.batch_size * published.num_minibatches
    assert (ours.num_envs, ours.num_minibatches, ours.advantage_horizon) == (2048, 32, 30)
    assert (ours.gamma, ours.learning_rate, ours.update_epochs) == (0.995, 1e-3, 16)
    assert (ours.reward_scaling, ours.total_steps, ours.episode_length) == (10.0, 60_000_000, 1000)
    # Sizes given on the command line win over the published ones.
    assert brax_settings(reference_args("playground:CheetahRun", num_envs=64))["num_envs"] == 64


def test_the_reference_keeps_brax_ant_settings_for_brax_tasks():
    """For a Brax task nothing moved: our runs get the ``gpu`` preset's Brax values."""
    from benchmarks.brax_ppo import PUBLISHED_ANT, matching_overrides
    from experiments.brax_reference import brax_settings

    brax = brax_settings(reference_args("ant"))
    assert {k: brax[k] for k in PUBLISHED_ANT} == PUBLISHED_ANT
    ours = make_config(matching_overrides("ant", brax, eval_every=3))
    gpu = make_config({"preset": "gpu", "env": "ant"})
    for key in ("gamma", "learning_rate", "update_epochs", "reward_scaling", "num_envs", "num_minibatches"):
        assert getattr(ours, key) == getattr(gpu, key), key
    assert (ours.unroll_length, ours.advantage_horizon, ours.total_steps) == (80, 5, 10_000_000)


def test_the_reference_trains_playgrounds_task_with_both_trainers(tmp_path):
    """Tiny sizes: our oracle and Brax's PPO on Playground's env each train and evaluate."""
    import json

    from experiments import brax_reference

    sizes = "--num-envs 8 --brax-unroll-length 4 --brax-batch-size 8 --brax-num-minibatches 2 --brax-num-evals 4"
    argv = f"--env {TASK} --steps 1920 --episode-length 20 --num-eval-envs 4 --eval-every 10 {sizes}".split()
    brax_reference.main([*argv, "--only", "ppo,brax", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    runs = {r["name"]: r for r in summary["runs"]}
    assert set(runs) == {"oracle_ppo_clean", "brax_ppo"}, runs
    assert all("error" not in r for r in runs.values()), runs
    assert runs["oracle_ppo_clean"]["finite"] and np.isfinite(runs["brax_ppo"]["final_reward"])
    assert runs["oracle_ppo_clean"]["config"]["gamma"] == 0.995  # Playground's discount
    assert (tmp_path / "brax_ppo_curve.csv").exists() and (tmp_path / "oracle_ppo_clean_curve.csv").exists()
