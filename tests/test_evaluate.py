"""The paper's protocol (train, keep the best, execute it) and the evaluation metrics.

One tiny BI-PPO protocol program, vmapped over two settings — clean (η = 0, σ = 0) and
corrupted (η = 0.5, σ = 1) — serves the module; ``make_train`` of the same config and an
outside ``execute`` of the kept parameters are the independent references.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bippo_jax.belief import Belief
from bippo_jax.config import ConfigError, make_config
from bippo_jax.evaluate import Snapshot, TestSetting, _keep_better, execute, make_protocol, with_setting
from bippo_jax.rollout import accumulate_alive, belief_calibration, env_step, reset, run_episodes
from bippo_jax.train import make_train, make_trainer

ETAS, SIGMAS = (0.0, 0.5), (0.0, 1.0)
NUM_EPISODES = 3
NUM_SAMPLED = NUM_EPISODES  # the protocol's episodes with sampled actions: as many, as the sweep runs
TESTS = (  # executed after training, besides the training setting (which is MAR)
    TestSetting("mcar", None, None, None),  # the run's own η and σ
    TestSetting("burst", None, None, 1.0),
    TestSetting("dead", 0.3, 0.0, None),
    TestSetting("burst", 0.3, 0.0, 20.0),
)


@pytest.fixture(scope="module")
def config():
    return make_config(
        dict(
            method="bi",
            backend="spring",  # the protocol's logic, not the physics: the cheapest env step to compile
            mechanism="mar",
            num_envs=4,
            unroll_length=8,
            seq_len=8,
            num_minibatches=1,
            update_epochs=1,
            total_steps=5 * 32,  # 5 updates: two chunks of 2, then one of 1
            episode_length=20,
            eval_every=2,
            num_eval_envs=4,
            max_grad_norm=float("inf"),  # one backward pass: a smaller program to compile
        )
    )


@pytest.fixture(scope="module")
def protocol(config):
    return make_protocol(config, NUM_EPISODES, sampled_episodes=NUM_SAMPLED, test_settings=TESTS)


@pytest.fixture(scope="module")
def result(protocol):
    keys = jax.random.split(jax.random.PRNGKey(3), len(ETAS))
    out = jax.jit(jax.vmap(protocol.run))(keys, jnp.asarray(ETAS), jnp.asarray(SIGMAS))
    return keys, jax.tree.map(np.asarray, out)


def test_protocol_trains_exactly_as_make_train(config, result):
    keys, out = result
    plain = make_train(dataclasses.replace(config, eval_every=0))
    _, metrics = jax.jit(jax.vmap(plain))(keys, jnp.asarray(ETAS), jnp.asarray(SIGMAS))
    assert set(out.metrics) == set(metrics)
    for name, value in metrics.items():
        np.testing.assert_allclose(out.metrics[name], np.asarray(value), rtol=1e-5, atol=1e-6, err_msg=name)


def test_protocol_evaluates_after_every_chunk_and_keeps_the_first_best(result):
    _, out = result
    np.testing.assert_array_equal(out.eval_updates, [[2, 4, 5]] * len(ETAS))
    for i in range(len(ETAS)):
        first_best = int(np.argmax(out.eval_returns[i]))
        assert out.best.eval_return[i] == out.eval_returns[i].max()
        assert out.best.update[i] == out.eval_updates[i, first_best]


def test_a_grid_paused_and_resumed_gives_what_the_one_program_gives(protocol, result, tmp_path):
    """experiments.resumable: the protocol's stages as a host loop, paused after chunk 1 of
    3 (the clock passes the deadline during chunk 1), its carry saved and restored, then
    finished, the last chunk's one update included: everything ``Protocol.run`` returns, the
    environments' and beliefs' carry included."""
    from experiments.resumable import GridStateError, run_grid

    keys, out = result
    args = (protocol, keys, jnp.asarray(ETAS), jnp.asarray(SIGMAS))
    state_dir, identity = str(tmp_path / "grid"), {"program": "test", "runs": 2}
    now = [0.0]

    def log(message: str) -> None:
        if message.startswith("chunk 1 of"):
            now[0] = 2.0  # past the deadline below

    paused = run_grid(*args, state_dir=state_dir, identity=identity, deadline=1.0, clock=lambda: now[0], log=log)
    assert paused.result is None and (paused.chunks_done, paused.num_chunks) == (1, 3)
    # Resumed on the same kind of device 1 ms before the deadline: chunk 1's saved pace
    # (far over 1 ms) keeps chunk 2 from starting, and the message names it.
    said = []
    again = run_grid(*args, state_dir=state_dir, identity=identity, deadline=1.0, clock=lambda: 0.999, log=said.append)
    assert again.result is None and again.chunks_done == 1
    assert said[-1].startswith("paused after chunk 1 of 3: the next would end at 1.2 × the last chunk's")
    with pytest.raises(GridStateError, match="another program"):
        run_grid(*args, state_dir=state_dir, identity={"program": "other", "runs": 2})
    resumed = run_grid(*args, state_dir=state_dir, identity=identity)
    assert resumed.chunks_done == 3 and resumed.run_s > 0
    got, want = jax.tree_util.tree_leaves_with_path(resumed.result), jax.tree_util.tree_leaves_with_path(out)
    assert [p for p, _ in got] == [p for p, _ in want]
    for (path, a), (_, b) in zip(got, want, strict=True):
        name = jax.tree_util.keystr(path)
        # The host loop and the one program are two XLA compilations, equal only to float32
        # rounding. The belief's NLL amplifies it in the noiseless setting, where Σ is nearly
        # singular on the observed block: there it differed by ~1e-4 relative (6e-4 nats, on
        # an AMD EPYC host, 2026-12-20) while every other leaf held 1e-5. 1e-3 nats per
        # dimension is far below anything the NLL is read for.
        tolerance = dict(rtol=0, atol=1e-3) if name.endswith((".belief_nll", ".belief_nll_median")) else {}
        np.testing.assert_allclose(a, b, **({"rtol": 1e-5, "atol": 1e-6} | tolerance), err_msg=name)


def test_a_saved_pace_counts_only_on_the_kind_of_device_that_measured_it():
    """A CPU chunk's 20 minutes must not keep a GPU from starting one (experiments.resumable)."""
    from experiments.resumable import saved_pace

    meta = {"chunk_s": 1200.0, "device": "cpu"}
    assert saved_pace(meta, "cpu") == 1200.0
    assert saved_pace(meta, "NVIDIA H200") is None
    assert saved_pace({"chunk_s": 60.0}, "NVIDIA H200") is None  # saved before the device was recorded


def test_the_executed_episodes_are_those_of_the_kept_parameters(protocol, config, result):
    keys, out = result
    i = 1
    best = jax.tree.map(lambda x: jnp.asarray(x[i]), out.best)
    setting = jax.tree.map(lambda x: jnp.asarray(x[i]), out.state.setting)
    again = execute(
        protocol.env,
        protocol.agent,
        best.params,
        best.norm,
        setting,
        jax.random.fold_in(keys[i], 1),
        NUM_EPISODES,
        config.episode_length,
    )
    for name in again._fields:
        np.testing.assert_allclose(getattr(out.episodes, name)[i], np.asarray(getattr(again, name)), rtol=1e-5)


def test_the_test_settings_execute_the_kept_parameters_under_other_mechanisms(protocol, config, result):
    keys, out = result
    assert len(out.tests) == len(TESTS)
    i = 1  # the corrupted run (η = 0.5, σ = 1)
    mcar, burst_1, dead, burst_20 = (jax.tree.map(lambda x, i=i: x[i], t) for t in out.tests)
    for name in mcar._fields:  # one key for all settings: burst with L = 1 draws MCAR's masks
        np.testing.assert_allclose(getattr(burst_1, name), getattr(mcar, name), rtol=1e-6, err_msg=name)
    assert not np.allclose(dead.imputation_mse, burst_20.imputation_mse)
    best = jax.tree.map(lambda x: jnp.asarray(x[i]), out.best)
    setting = jax.tree.map(lambda x: jnp.asarray(x[i]), out.state.setting)
    for got, test in ((dead, TESTS[2]), (burst_20, TESTS[3]), (mcar, TESTS[0])):
        again = execute(
            protocol.env,
            protocol.agent,
            best.params,
            best.norm,
            with_setting(setting, test.eta, test.sigma, test.mechanism, test.burst_length),
            jax.random.fold_in(keys[i], 4),
            NUM_EPISODES,
            config.episode_length,
        )
        for name in again._fields:
            np.testing.assert_allclose(getattr(got, name), np.asarray(getattr(again, name)), rtol=1e-5, err_msg=name)


def test_the_sampled_episodes_execute_the_kept_parameters_with_sampled_actions(protocol, config, result):
    """``sampled_episodes``: the same best parameters and setting, acting with sampled
    actions from their own key, so their episodes are not the mean action's."""
    keys, out = result
    assert out.sampled_episodes.reward.shape == (len(ETAS), NUM_SAMPLED)
    i = 1
    best = jax.tree.map(lambda x: jnp.asarray(x[i]), out.best)
    setting = jax.tree.map(lambda x: jnp.asarray(x[i]), out.state.setting)
    args = (protocol.env, protocol.agent, best.params, best.norm, setting)
    again = execute(*args, jax.random.fold_in(keys[i], 3), NUM_SAMPLED, config.episode_length, deterministic=False)
    for name in again._fields:
        np.testing.assert_allclose(getattr(out.sampled_episodes, name)[i], np.asarray(getattr(again, name)), rtol=1e-5)
    mean_action = execute(*args, jax.random.fold_in(keys[i], 3), NUM_SAMPLED, config.episode_length)
    # every episode here lasts its 20 steps, so the rewards tie; the states visited differ
    assert not np.allclose(np.asarray(mean_action.imputation_mse), out.sampled_episodes.imputation_mse[i])


def test_the_sampled_episodes_may_be_fewer_than_the_executed_ones(config):
    """Unequal counts take two episode loops (equal ones, the sweep's, one vmapped over the
    mode): the same executions of the kept parameters either way."""
    protocol = make_protocol(config, 1, sampled_episodes=2)
    key = jax.random.PRNGKey(5)
    out = jax.jit(protocol.run)(key, 0.5, 1.0)
    assert out.episodes.reward.shape == (1,) and out.sampled_episodes.reward.shape == (2,)
    args = (protocol.env, protocol.agent, out.best.params, out.best.norm, out.state.setting)
    for got, k, n, deterministic in ((out.episodes, 1, 1, True), (out.sampled_episodes, 3, 2, False)):
        again = execute(*args, jax.random.fold_in(key, k), n, config.episode_length, deterministic=deterministic)
        for name in again._fields:
            # Two compilations of one computation, equal to float32 rounding; the NLL, a sum of
            # terms of both signs, sat near 0.09 nats here and differed by 1e-6 (1.3e-5 relative).
            tolerance = dict(atol=1e-5) if name.startswith("belief_nll") else {}
            np.testing.assert_allclose(getattr(got, name), getattr(again, name), rtol=1e-5, err_msg=name, **tolerance)


def test_clean_beliefs_are_exact_and_corrupted_ones_are_scored(result):
    _, out = result
    e = out.episodes
    assert e.reward.shape == e.imputation_mse.shape == (len(ETAS), NUM_EPISODES)
    assert np.all(e.length >= 1) and np.all(e.length <= 20)
    # η = 0, σ = 0: every component observed without noise, so μ_t = s_t exactly.
    assert np.all(e.imputation_mse[0] < 1e-8) and np.all(e.belief_coverage[0] == 1.0)
    # η = 0.5, σ = 1: the belief is off the clean state, scored with a finite NLL.
    assert np.all(e.imputation_mse[1] > 1e-4)
    assert np.all((e.belief_coverage[1] > 0.0) & (e.belief_coverage[1] <= 1.0))
    assert np.all(np.isfinite(e.belief_nll)) and np.all(np.isfinite(e.belief_nll_median))


def _without_density_at_some_steps(belief, clean):
    """belief_calibration, with the NLL NaN at about half the steps (a function of the
    state, so the reference below meets the same ones): a stand-in for a covariance that
    float32 rounding left indefinite."""
    nll, coverage = belief_calibration(belief, clean)
    return jnp.where(jnp.floor(jnp.sum(clean) * 1e3) % 2 == 0, jnp.nan, nll), coverage


def test_median_nll_is_the_median_over_the_first_episodes_steps(config, monkeypatch):
    """run_episodes' per-episode NLL median and mean against a reference: a scan over every
    step, numpy's statistics over each env's first-episode steps only, leaving out and
    counting the steps whose belief has no density."""
    import bippo_jax.rollout

    monkeypatch.setattr(bippo_jax.rollout, "belief_calibration", _without_density_at_some_steps)
    trainer = make_trainer(config)
    env, agent = trainer.env, trainer.agent
    state = trainer.init(jax.random.PRNGKey(0), 0.5, 1.0)
    # Untrained, with a slight push on the cart: the poles fall after 12 or 13 steps, so some
    # envs' first episodes end while others run on (auto-reset steps must not count).
    params = jax.tree.map(lambda x: x, state.params)
    head = params["actor_critic"]["params"]["policy_head"]["Dense_1"]
    head["bias"] = head["bias"] + 0.3
    num_envs, length, key = 8, config.episode_length, jax.random.PRNGKey(11)
    setting, norm = state.setting, state.norm
    got = jax.jit(
        lambda p, k: run_episodes(env, agent, p, norm, setting, k, num_envs, length, True, belief_stats=True)
    )(params, key)

    def reference(params, key):
        k_reset, k_steps = jax.random.split(key)
        carry = reset(env, agent, params, k_reset, num_envs, setting)

        def step(loop, k):
            carry, alive = loop
            carry, (transition, _) = env_step(env, agent, params, norm, setting, carry, k, True)
            nll, _ = jax.vmap(_without_density_at_some_steps)(carry.agent_state, transition.inp.clean_obs)
            done = transition.termination + transition.truncation > 0
            return (carry, alive & ~done), (nll, alive)

        _, per_step = jax.lax.scan(step, (carry, jnp.ones((num_envs,), bool)), jax.random.split(k_steps, length))
        return per_step

    nll, alive = map(np.asarray, jax.jit(reference)(params, key))
    lengths = alive.sum(axis=0)
    assert len(set(lengths.tolist())) > 1, f"every episode lasted {lengths[0]} steps: the check needs unequal ones"
    np.testing.assert_array_equal(np.asarray(got.length), lengths)
    without = ~np.isfinite(nll[alive])
    assert 0 < without.mean() < 1, f"{without.mean():.0%} of the steps lack a density: the check needs a mix"
    for b in range(num_envs):
        steps = nll[alive[:, b], b]
        scored = steps[np.isfinite(steps)]
        np.testing.assert_allclose(float(got.belief_nll_median[b]), np.median(scored), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(float(got.belief_nll[b]), np.mean(scored), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(float(got.belief_nll_invalid[b]), np.mean(~np.isfinite(steps)), rtol=1e-6)


def test_a_belief_without_a_density_gets_a_nan_likelihood_and_a_finite_coverage():
    """Σ = diag(1, −1e-6), what float32 cancellation leaves of a noiselessly observed
    component: no Gaussian density (run_episodes counts the step in belief_nll_invalid and
    leaves it out of the NLL), yet the coverage reads the clipped variance as a number."""
    belief = Belief(mean=jnp.zeros(2), cov=jnp.diag(jnp.array([1.0, -1e-6])))
    nll, coverage = belief_calibration(belief, jnp.array([1.0, 0.0]))
    assert np.isnan(float(nll))
    assert float(coverage) == 1.0  # |1| <= 2·1, and |0| <= 2·√max(−1e-6, 0) = 0


def test_steps_after_an_episode_ended_add_nothing_even_when_they_are_nan():
    sums = (jnp.array([1.0, 2.0]), jnp.array([3.0, 4.0]))
    increments = (jnp.array([jnp.nan, 10.0]), jnp.array([jnp.inf, 1.0]))
    alive = jnp.array([0.0, 1.0])
    got = accumulate_alive(sums, increments, alive)
    np.testing.assert_array_equal(np.asarray(got[0]), [1.0, 12.0])
    np.testing.assert_array_equal(np.asarray(got[1]), [3.0, 5.0])


def test_belief_calibration_by_hand():
    belief = Belief(mean=jnp.zeros(2), cov=jnp.diag(jnp.array([1.0, 4.0])))
    nll, coverage = belief_calibration(belief, jnp.array([1.0, 5.0]))
    expected = 0.5 * (1.0 + 25.0 / 4.0 + math.log(4.0) + 2 * math.log(2 * math.pi)) / 2
    assert float(nll) == pytest.approx(expected, rel=1e-5)
    assert float(coverage) == 0.5  # |1| <= 2·1 inside, |5| > 2·2 outside


def test_keep_better_takes_strict_improvements_only():
    old = Snapshot(params={"w": jnp.ones(2)}, norm=None, eval_return=jnp.array(5.0), update=jnp.array(2))
    tie = Snapshot(params={"w": jnp.zeros(2)}, norm=None, eval_return=jnp.array(5.0), update=jnp.array(4))
    better = tie._replace(eval_return=jnp.array(6.0))
    assert int(_keep_better(old, tie).update) == 2
    kept = _keep_better(old, better)
    assert int(kept.update) == 4 and float(kept.params["w"][0]) == 0.0


def test_protocol_needs_evaluations():
    with pytest.raises(ConfigError, match="eval_every=0"):
        make_protocol(make_config({"eval_every": 0}))
    with pytest.raises(ConfigError, match="episodes=0"):
        make_protocol(make_config({"eval_every": 2}), num_episodes=0)
    for bad in (-1, True, 1.5):
        with pytest.raises(ConfigError, match="sampled_episodes="):
            make_protocol(make_config({"eval_every": 2}), sampled_episodes=bad)


def test_model_check_scores_components_seen_at_two_steps_of_one_episode():
    """experiments.model_check: model (μ̃_t − s_t)², persistence (s_{t−1} − s_t)² and zero s_t²,
    over components observed at t−1 and t where t does not start an episode; belief
    (μ_t − s_t)², the prior's error and variance, and FA's fill over the components missing at t."""
    from bippo_jax.methods.base import StepInput
    from experiments.model_check import one_step_errors, parse_groups

    clean = np.array([[[1.0, 2.0]], [[2.0, 4.0]], [[4.0, 0.0]], [[5.0, 1.0]]])  # [T=4, B=1, D=2]
    mask = np.array([[[1, 1]], [[1, 0]], [[1, 1]], [[1, 0]]], bool)
    is_first = np.array([[False], [False], [False], [True]])
    prior, posterior = clean + 0.5, clean + 2.0
    obs = np.where(mask, clean, 0.0)
    inputs = StepInput(obs=obs, mask=mask, clean_obs=clean, prev_action=None, is_first=is_first, key=None)
    prior_var = np.full_like(clean, 0.5)
    got = one_step_errors(inputs, prior, prior_var, posterior, parse_groups("a:0:1,b:1:2", 2))
    # dimension 0 is scored at t = 1, 2 (t = 3 starts an episode); dimension 1 nowhere (missing at t = 1)
    want = {"model": 0.25, "persistence": (1.0 + 4.0) / 2, "zero": (4.0 + 16.0) / 2, "count": 2}
    assert {k: got["a"][k] for k in want} == want
    missing_kinds = ("prior", "prior_var", "belief", "fill")
    assert got["a"]["missing_count"] == 0 and all(np.isnan(got["a"][k]) for k in missing_kinds)
    # dimension 1 is missing at t = 1 (FA carries 2 from t = 0: error 4) and t = 3 (an episode
    # start: FA fills 0, error 1); the belief is off by 2 at both
    assert got["b"]["count"] == 0 and got["b"]["missing_count"] == 2
    assert [got["b"][k] for k in missing_kinds] == [0.25, 0.5, 4.0, (4.0 + 1.0) / 2]
    assert parse_groups("", 3) == {"all": slice(0, 3)}
    for bad in ("vel:13", "vel:3:2", "vel:0:4", "vel:a:2"):
        with pytest.raises(ValueError, match="--groups entry"):
            parse_groups(bad, 3)


def test_model_check_predicts_from_the_belief_each_recorded_step_started_from(protocol, result):
    """The state recorded before step t is b_{t−1}: noiseless and nothing missing, b_t's mean is x_t;
    the prior at an episode's first step is the learned b̃_1."""
    from experiments.model_check import priors, rollout_inputs

    _, out = result
    pick = lambda tree: jax.tree.map(lambda x: jnp.asarray(x[0]), tree)  # noqa: E731  # run 0: η = σ = 0
    state = pick(out.state)
    inputs, previous, posterior = rollout_inputs(
        protocol.env, protocol.agent, state.params, state.norm, state.setting, jax.random.PRNGKey(5), 2, 30, True
    )
    np.testing.assert_allclose(posterior.mean, inputs.obs, atol=1e-4)
    np.testing.assert_array_equal(previous.mean[1:], posterior.mean[:-1])
    prior, prior_var = map(np.asarray, priors(protocol.agent, state.params, inputs, previous))
    first = np.asarray(inputs.is_first)
    assert first[0].all() and first[1:].any()  # 30 steps hold a reset of the 20-step episodes
    initial_mean = np.asarray(state.params["imputer"]["initial"]["params"]["mean"])
    np.testing.assert_allclose(prior[first], np.broadcast_to(initial_mean, prior[first].shape), atol=1e-6)
    assert not np.allclose(prior[~first], np.asarray(previous.mean)[~first], atol=1e-4)  # the model moved them
    initial_var = np.diagonal(
        np.asarray(
            protocol.agent.imputer.predict_fn(
                state.params["imputer"], prior.shape[-1], protocol.agent.first_layer_fn(state.params)
            )[1].cov
        )
    )
    np.testing.assert_allclose(prior_var[first], np.broadcast_to(initial_var, prior_var[first].shape), rtol=1e-5)
    assert (prior_var > 0).all()


def test_selection_by_training_return_scores_each_chunk_by_its_training_episodes(config):
    """``select_by="training"``: each chunk's score is the mean of its updates' episode_return
    (the last chunk: its one active update), no evaluation runs, the best chunk is kept, and
    training is the same as under evaluation."""
    protocol = make_protocol(config, 1, select_by="training")
    key = jax.random.PRNGKey(3)
    out = jax.jit(protocol.run)(key, 0.5, 1.0)
    returns = np.asarray(out.metrics["episode_return"])
    expected = [returns[0:2].mean(), returns[2:4].mean(), returns[4]]
    np.testing.assert_allclose(np.asarray(out.eval_returns), expected, rtol=1e-6)
    assert len(set(np.round(expected, 4))) > 1  # the scores differ, so the choice means something
    best = int(np.argmax(expected))
    assert int(out.best.update) == int(out.eval_updates[best])
    plain = make_train(dataclasses.replace(config, eval_every=0))(key, 0.5, 1.0)[1]
    np.testing.assert_allclose(returns, np.asarray(plain["episode_return"]), rtol=1e-5)
    with pytest.raises(ConfigError, match="select_by='best'"):
        make_protocol(config, select_by="best")


def test_selection_by_update_keeps_the_parameters_that_collected_the_best_training_return(config):
    """``select_by="update"``: after every update k the parameters θ_k that collected its
    rollout are kept if its episode_return is the best so far (the paper's model every
    2,048 steps); the kept model is θ_{k*}, training is unchanged, a chunk's score is its
    best update's."""
    protocol = make_protocol(config, 1, select_by="update")
    key = jax.random.PRNGKey(3)
    out = jax.jit(protocol.run)(key, 0.5, 1.0)
    returns = np.asarray(out.metrics["episode_return"])
    np.testing.assert_allclose(np.asarray(out.eval_returns), [returns[0:2].max(), returns[2:4].max(), returns[4]])
    best = int(np.argmax(returns))  # ties keep the earlier, as argmax does
    assert len(set(np.round(returns, 4))) > 1
    assert int(out.best.update) == best  # θ_k: the parameters after k updates
    plain_config = dataclasses.replace(config, eval_every=0)
    plain_state, plain = make_train(plain_config)(key, 0.5, 1.0)
    np.testing.assert_allclose(returns, np.asarray(plain["episode_return"]), rtol=1e-5)
    trainer = make_trainer(plain_config)
    after_best = trainer.run(trainer.init(key, 0.5, 1.0), best)[0] if best else trainer.init(key, 0.5, 1.0)
    for kept, expected in zip(jax.tree.leaves(out.best.params), jax.tree.leaves(after_best.params), strict=True):
        np.testing.assert_allclose(kept, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.best.norm.mean, after_best.norm.mean, rtol=1e-5, atol=1e-6)
