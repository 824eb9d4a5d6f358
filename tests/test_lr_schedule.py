"""``lr_schedule=linear``: Baselines' ppo2 anneal, α_u = lr · (1 − u / U) within update u.

The optimizer is checked against a constant-rate Adam fed the same gradients (Adam's
moments do not depend on the step size, so each update must be the constant one times the
schedule's factor), and a short two-phase run checks that each phase's Adam state counts
its own gradient steps, so that both anneal to 0 at the run's last update.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from bippo_jax.config import ConfigError, make_config, resume_config, saved_config
from bippo_jax.train import make_optimizer, make_trainer, step_size_schedule

STEPS_PER_UPDATE, NUM_UPDATES = 3, 4


def _config(**overrides):
    base = dict(env="inverted_pendulum", backend="spring", method="bi", total_steps=NUM_UPDATES * 8 * 16)
    return make_config({**base, "num_envs": 8, "unroll_length": 16, "seq_len": 8, **overrides})


def test_linear_schedule_scales_each_update_by_one_minus_its_fraction():
    linear = make_optimizer(_config(lr_schedule="linear"), STEPS_PER_UPDATE)
    constant = make_optimizer(_config(), STEPS_PER_UPDATE)
    params = {"w": jnp.arange(3.0)}
    states = [linear.init(params), constant.init(params)]
    for n in range(STEPS_PER_UPDATE * NUM_UPDATES):
        grads = {"w": jnp.asarray([1.0, -2.0, 0.5]) * (n + 1)}
        (step_linear, states[0]), (step_constant, states[1]) = (
            opt.update(grads, state, params) for opt, state in zip((linear, constant), states, strict=True)
        )
        factor = 1.0 - (n // STEPS_PER_UPDATE) / NUM_UPDATES
        np.testing.assert_allclose(step_linear["w"], factor * step_constant["w"], rtol=1e-6)


def test_constant_schedule_keeps_the_float_step_size_and_its_state():
    config = _config()
    assert step_size_schedule(config, STEPS_PER_UPDATE) == config.learning_rate
    state = make_optimizer(config, STEPS_PER_UPDATE).init({"w": jnp.zeros(2)})
    assert jax.tree.structure(state) == jax.tree.structure(optax.adam(3e-4).init({"w": jnp.zeros(2)}))


def test_unknown_schedule_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match="lr_schedule='cosine'.*constant, linear"):
        _config(lr_schedule="cosine")


def _counts(opt_state) -> set[int]:
    return {int(leaf) for path, leaf in jax.tree_util.tree_leaves_with_path(opt_state) if "count" in str(path[-1])}


def test_each_phase_anneals_to_zero_at_the_last_update():
    config = _config(lr_schedule="linear", model_epochs=1, share_first_layer=False, update_epochs=2, num_minibatches=2)
    trainer = make_trainer(config)
    state, _ = trainer.run(trainer.init(jax.random.PRNGKey(0)), config.num_updates, 0)
    phases = {
        "actor_critic": config.update_epochs * config.num_minibatches,
        "imputer": config.model_epochs * config.num_minibatches,
    }
    for part, steps in phases.items():
        (count,) = _counts(state.opt_state[part])
        assert count == config.num_updates * steps, part
        assert float(step_size_schedule(config, steps)(jnp.asarray(count))) == 0.0, part
        last = float(step_size_schedule(config, steps)(jnp.asarray(count - 1)))
        assert last == pytest.approx(config.learning_rate / config.num_updates), part


def test_a_run_saved_before_the_key_existed_restores_with_its_constant_rate():
    saved = make_config({"preset": "paper"}).to_dict()
    assert saved.pop("lr_schedule") == "linear"  # the paper preset anneals now
    assert saved_config(saved).lr_schedule == "constant"
    assert resume_config(saved, {"total_steps": "4e6"}).lr_schedule == "constant"
    assert saved_config({**saved, "lr_schedule": "linear"}).lr_schedule == "linear"
