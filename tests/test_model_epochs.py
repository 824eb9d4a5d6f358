"""``model_epochs``: the update split into an actor-critic phase and a model phase.

Without a shared first layer the model's gradient reaches only the imputer's parameters and
the actor-critic's only the actor-critic's (the policy sees the belief under a
stop-gradient), and Adam is elementwise. Two exact consequences are checked:

- with one gradient step per update (one epoch, one minibatch) the joint step sees the
  rollout's beliefs, so splitting it in two phases must train identically, update after
  update: this checks the stored policy inputs (their alignment after the shuffle), the
  actor-critic phase's loss and V for recomputed advantages (per epoch, and per minibatch
  from the stored policy input after each sequence), the policy inputs re-filtered into the
  units of a normalizer updated before the update, and the two Adam states;
- the model's trajectory never depends on the actor-critic, so after one update with as
  many model epochs as epochs (the phases shuffle alike) the model must equal the joint
  update's, while the actor-critic, trained on fixed instead of re-filtered beliefs, differs.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from bippo_jax.config import ConfigError, make_config
from bippo_jax.train import make_train

LOSSES = ("policy_objective", "value_loss", "model_nll", "approx_kl", "grad_norm")
BASE = dict(
    env="inverted_pendulum",
    backend="spring",
    method="bi",
    mechanism="mar",
    eta=0.3,
    num_envs=16,
    unroll_length=32,
    seq_len=8,
    num_minibatches=4,
    share_first_layer=False,
)


def run(**overrides):
    return _run(make_config(BASE | overrides))


@functools.cache
def _run(config):
    state, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(5))
    return state, jax.tree.map(np.asarray, metrics)


def assert_close(a, b, err_msg=""):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6, err_msg=err_msg), a, b)


@pytest.mark.parametrize(
    "recompute",
    [
        dict(recompute_advantages="epoch"),
        # Brax's two: GAE inside each minibatch (the split update acts one step past each
        # sequence on the stored policy input there, the joint one re-filters to it; 4-step
        # windows divide seq_len), and the normalizer updated first (the split update
        # re-filters its policy inputs into the new units once, the joint one every step)
        dict(recompute_advantages="minibatch", advantage_horizon=4, normalize_before_update=True),
    ],
    ids=["epoch", "minibatch_normalize_first"],
)
def test_one_step_per_update_trains_as_the_joint_update(recompute):
    layout = dict(total_steps=3 * 16 * 32, update_epochs=1, num_minibatches=1, **recompute)
    (joint, joint_metrics), (split, split_metrics) = run(**layout), run(**layout, model_epochs=1)
    for name in LOSSES:
        assert_close(split_metrics[name], joint_metrics[name], err_msg=name)
    assert_close(split.params, joint.params)
    assert set(split.opt_state) == {"actor_critic", "imputer"}  # one Adam state per phase


def test_model_phase_trains_the_model_as_the_joint_update():
    layout = dict(total_steps=16 * 32, update_epochs=2)
    (joint, joint_metrics), (split, split_metrics) = run(**layout), run(**layout, model_epochs=2)
    assert_close(split.params["imputer"], joint.params["imputer"])
    assert_close(split_metrics["model_nll"], joint_metrics["model_nll"], err_msg="model_nll")
    # the actor-critic learned on the rollout's beliefs, not on ones re-filtered as the model moved
    differs = jax.tree.map(
        lambda x, y: not np.allclose(x, y, rtol=1e-6, atol=0),
        split.params["actor_critic"],
        joint.params["actor_critic"],
    )
    assert any(jax.tree.leaves(differs))
    for name in LOSSES:
        assert np.all(np.isfinite(split_metrics[name])), name


def test_the_model_phase_reads_the_rollout_states_as_one_epoch_refiltered():
    """``refilter=rollout`` with one model epoch: the actor-critic phase leaves the model
    alone, so the epoch's re-filtering would compute the rollout's own beliefs: both train alike."""
    layout = dict(total_steps=2 * 16 * 32, update_epochs=2, model_epochs=1, num_minibatches=4)
    (epoch, epoch_metrics), (rollout, rollout_metrics) = (
        run(**layout, refilter="epoch"),
        run(**layout, refilter="rollout"),
    )
    for name in LOSSES:
        assert_close(rollout_metrics[name], epoch_metrics[name], err_msg=name)
    assert_close(rollout.params, epoch.params)


@pytest.mark.parametrize(
    "overrides, named",
    [
        (dict(share_first_layer=True), "share_first_layer=true"),
        (dict(method="dr"), "method='dr'"),
    ],
)
def test_model_epochs_conflicts_are_named(overrides, named):
    with pytest.raises(ConfigError, match=f"model_epochs=1 trains the model apart .* with {named}"):
        make_config(BASE | dict(model_epochs=1) | overrides)


def test_model_epochs_must_be_a_non_negative_integer():
    with pytest.raises(ConfigError, match=r"model_epochs=-1: must be an integer >= 0"):
        make_config(BASE | dict(model_epochs=-1))
    assert make_config(BASE | {"model_epochs": "2"}).model_epochs == 2  # the command line's strings


def test_the_gpu_preset_runs_bi_in_two_phases_and_every_other_setup_jointly():
    """The gpu preset's value for ``bi`` (its throughput default, docs/results.md, "Speed"):
    model_epochs=1 for bi alone, under the user's own value; the paper and cpu presets and the
    other methods keep Algorithm 1's joint update, and dr/adr stay valid on the gpu preset."""
    assert make_config({"preset": "gpu"}).model_epochs == 1
    assert make_config({"preset": "gpu", "method": "bi", "model_epochs": "0"}).model_epochs == 0
    assert make_config({"preset": "gpu", "model_epochs": 2}).model_epochs == 2
    for method in ("ei", "fa", "dr", "adr", "ppo"):
        assert make_config({"preset": "gpu", "method": method}).model_epochs == 0, method
    assert make_config({"preset": "paper"}).model_epochs == 0
    assert make_config({}).model_epochs == 0
    saved = make_config({"preset": "gpu"}).to_dict()  # a saved config rebuilds as it was
    assert make_config(saved).model_epochs == 1
    assert make_config({**saved, "model_epochs": 0}).model_epochs == 0


def test_a_conflict_with_the_presets_model_epochs_says_where_the_value_came_from():
    origin = r"set model_epochs=0 \(model_epochs=1 is the gpu preset's value for method='bi'\)"
    with pytest.raises(ConfigError, match=origin):
        make_config({"preset": "gpu", "share_first_layer": True, "model_hidden_size": 0})
