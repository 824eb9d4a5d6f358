"""Brax's own PPO (``brax.training.agents.ppo.train``) as the reference trainer of the benchmarks.

Shared by ``benchmarks/throughput.py`` (its Brax row) and ``experiments/brax_reference.py``
(reward curves). Not part of the library: Brax's trainer stays out of ``bippo_jax`` (the library's design choice).

brax 0.14.2 calls ``jax.device_put_replicated``, which jax >= 0.10 removed;
``install_compat_shim`` puts back a one-host equivalent (stack a leading device axis) where
the attribute is missing.

Timing. Brax compiles its training epoch inside its first calls, so the wall time between
progress callbacks mixes compilation, training and evaluation. Under jax 0.10.2 (CPU) the
pmapped epoch is compiled twice, on the first and the second call, with identical
signatures (seen with ``jax_log_compiles``); a persistent compilation cache turns the
second into a cache hit. ``train`` therefore treats the first two epochs as warm-up and
uses Brax's own per-epoch ``training/walltime`` (the epoch call alone, blocked until
ready, without evaluation):

- ``steps_per_s``: env steps of the epochs after the first two / their training wall time
  (no compilation, no evaluation);
- ``compile_s``: the first two epochs' wall time minus what their steps take at that rate
  (the training epoch's compilation; the evaluator's is not included);
- ``steps_per_s_with_eval``: the same steps / host wall time between the callbacks that
  follow the second and the last epoch (includes evaluations, if any).

Before 2026-12-14, ``experiments/brax_reference.py`` divided by the time from the step-0
callback to the last one, which includes the first epochs' compilation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from bippo_jax.envs import default_backend, is_playground, playground_task

WARMUP_EPOCHS = 2  # Brax's epochs that include compilation (see above)

# Brax's published Ant settings (brax/training/learner README, mjx) at 4096 envs.
PUBLISHED_ANT = dict(
    reward_scaling=10,
    episode_length=1000,
    normalize_observations=True,
    action_repeat=1,
    unroll_length=5,
    num_minibatches=32,
    num_updates_per_batch=4,
    discounting=0.97,
    learning_rate=3e-4,
    entropy_cost=1e-2,
    num_envs=4096,
    batch_size=2048,
    num_eval_envs=128,
    seed=1,
)


# Brax's published HalfCheetah settings (its training notebook's PPO for halfcheetah).
# Brax publishes no PPO settings for Hopper (its notebook trains Hopper with SAC).
PUBLISHED_HALFCHEETAH = dict(
    reward_scaling=1,
    episode_length=1000,
    normalize_observations=True,
    action_repeat=1,
    unroll_length=20,
    num_minibatches=32,
    num_updates_per_batch=8,
    discounting=0.95,
    learning_rate=3e-4,
    entropy_cost=1e-3,
    num_envs=2048,
    batch_size=512,
    num_eval_envs=128,
    seed=1,
)


def steps_per_update(brax: dict[str, Any]) -> int:
    """Env steps in one of Brax's updates: ``batch_size · num_minibatches`` sequences of
    ``unroll_length`` steps."""
    return brax["batch_size"] * brax["num_minibatches"] * brax["unroll_length"]


def matching_overrides(env: str, brax: dict[str, Any], eval_every: int, preset: str = "gpu") -> dict[str, Any]:
    """Our config overrides laid out as Brax's settings ``brax`` lay out its samples.

    The same samples per update (Brax: ``batch_size · num_minibatches`` sequences of
    ``unroll_length`` steps; ours: ``num_envs × unroll_length`` steps) in the same number of
    minibatches, GAE within windows of Brax's unroll (``advantage_horizon``), and Brax's
    discount, learning rate, epochs, reward scaling and episode; the rest is ``preset``'s
    (``gpu``: no entropy bonus, Brax's is tuned for its tanh-squashed policy; ``brax``: Brax's
    PPO choices, whose entropy cost and sequences of Brax's unroll are then taken too).
    Evaluated as Brax evaluates: fresh envs, one full episode each, sampled actions.
    """
    per_update = steps_per_update(brax)
    if per_update % brax["num_envs"]:
        raise ValueError(f"Brax's {per_update} steps per update do not split over {brax['num_envs']} envs")
    overrides = dict(
        preset=preset,
        env=env,
        episode_length=brax["episode_length"],
        action_repeat=brax["action_repeat"],
        total_steps=brax["num_timesteps"],
        num_envs=brax["num_envs"],
        unroll_length=per_update // brax["num_envs"],
        num_minibatches=brax["num_minibatches"],
        advantage_horizon=brax["unroll_length"],  # Brax computes GAE within each unroll
        gamma=brax["discounting"],
        learning_rate=brax["learning_rate"],
        update_epochs=brax["num_updates_per_batch"],
        reward_scaling=brax["reward_scaling"],
        sigma=1.0,
        eval_every=eval_every,
        num_eval_envs=brax.get("num_eval_envs", 128),
        deterministic_eval=False,
    )
    if preset == "brax":
        overrides.update(entropy_coef=brax["entropy_cost"], seq_len=brax["unroll_length"])
    return overrides


def playground_settings(task: str) -> dict[str, Any]:
    """MuJoCo Playground's published PPO settings for a DM Control Suite ``task``
    (``mujoco_playground.config.dm_control_suite_params.brax_ppo_config``), as a flat dict of
    ``brax.training.agents.ppo.train`` arguments: for CheetahRun and WalkerWalk 60M steps,
    2,048 envs, 1,024 × 32 sequences of 30 steps per update, 16 epochs, γ 0.995, lr 1e-3,
    entropy cost 1e-2, reward scaling 10 and Brax's default networks."""
    from mujoco_playground.config import dm_control_suite_params

    return dict(dm_control_suite_params.brax_ppo_config(task).to_dict())


def reference_env(env_name: str) -> tuple[Any, dict[str, Any]]:
    """The env Brax's trainer gets for ``env_name``, and the extra ``train`` arguments it needs.

    A Brax task comes from ``brax.envs`` on its default backend and is wrapped by Brax's
    trainer. ``playground:<Task>`` is Playground's DM Control Suite task on MJX
    (``impl="jax"``, as ``bippo_jax.envs`` makes it), wrapped by Playground's own
    ``wrap_for_brax_training``, the way Playground trains it.
    """
    if is_playground(env_name):
        env = playground_task(env_name)
        from mujoco_playground import wrapper

        return env, {"wrap_env_fn": wrapper.wrap_for_brax_training}
    from brax import envs

    return envs.get_environment(env_name, backend=default_backend(env_name)), {}


def install_compat_shim() -> None:
    """Adds ``jax.device_put_replicated`` (removed in jax 0.10) for brax 0.14.2, if missing."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = lambda x, devs: jax.tree.map(
            lambda a: jnp.broadcast_to(jnp.asarray(a), (len(devs),) + jnp.shape(a)), x
        )


def train(
    env_name: str,
    settings: dict[str, Any],
    run_evals: bool = True,
    on_progress: Callable[[int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Runs ``brax.training.agents.ppo.train(**settings)`` on ``env_name`` (a Brax task or
    ``playground:<Task>``, ``reference_env``) and times it.

    ``settings`` must hold ``num_timesteps`` and ``num_evals`` (at least 4, so that at least
    one training epoch follows the two that compile). With ``run_evals=False`` Brax skips
    its evaluations and the callbacks carry training metrics only. Returns a dict with the
    timings described in the module docstring and, with evaluations, the eval reward curve
    (``curve_steps``, ``curve_rewards``).
    """
    if settings["num_evals"] < WARMUP_EPOCHS + 2:
        raise ValueError(f"num_evals must be >= {WARMUP_EPOCHS + 2}: the first {WARMUP_EPOCHS} epochs compile")
    install_compat_shim()
    from brax.training.agents.ppo import train as brax_ppo

    times, steps, walltimes, rewards = [], [], [], []

    def progress(step, metrics):
        times.append(time.perf_counter())
        steps.append(int(step))
        walltimes.append(float(metrics.get("training/walltime", 0.0)))
        if "eval/episode_reward" in metrics:
            rewards.append(float(metrics["eval/episode_reward"]))
        if on_progress is not None:
            on_progress(int(step), metrics)

    env, env_arguments = reference_env(env_name)
    start = time.perf_counter()
    brax_ppo.train(environment=env, progress_fn=progress, run_evals=run_evals, **env_arguments, **settings)
    total_s = time.perf_counter() - start

    # With evaluations, Brax reports step 0 before training; drop it for the epoch timings.
    first = 1 if run_evals else 0
    epoch_steps, epoch_wall, epoch_times = steps[first:], walltimes[first:], times[first:]
    warm = WARMUP_EPOCHS - 1  # index of the last warm-up epoch
    measured = epoch_steps[-1] - epoch_steps[warm]
    steps_per_s = measured / (epoch_wall[-1] - epoch_wall[warm])
    result = {
        "name": "brax_ppo",
        "config": {**settings, "env": env_name, "run_evals": run_evals},
        "env_steps": epoch_steps[-1],
        "measured_env_steps": measured,
        "steps_per_s": steps_per_s,
        "compile_s": epoch_wall[warm] - epoch_steps[warm] / steps_per_s,
        "steps_per_s_with_eval": measured / (epoch_times[-1] - epoch_times[warm]),
        "epoch_walltimes_s": [b - a for a, b in zip([0.0, *epoch_wall[:-1]], epoch_wall, strict=True)],
        "total_s": total_s,
    }
    if rewards:
        result.update(curve_steps=steps, curve_rewards=rewards, final_reward=rewards[-1], best_reward=max(rewards))
    return result
