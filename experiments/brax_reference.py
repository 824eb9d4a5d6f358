"""BI-PPO vs the oracle PPO vs Brax's own PPO, same task, budget, env count and sample layout.

    python -m experiments.brax_reference --steps 10000000 --out experiments/results/ant_reference
    python -m experiments.brax_reference --env hopper --num-envs 64 --brax-unroll-length 10 \
        --brax-batch-size 64 --brax-num-minibatches 8 --steps 300000 --out /tmp/hopper_reference

    python -m experiments.brax_reference --env playground:CheetahRun --out /tmp/cheetah_reference

Runs, in order: (1) BI-PPO with the paper's MAR mechanism, η = 0.3, σ = 1; (2) our oracle
``ppo`` on clean observations; (3) ``brax.training.agents.ppo.train``. The defaults are
Brax's published Ant settings at 4096 envs; for ``playground:<Task>`` they are Playground's
published PPO settings for that task (``brax_ppo.playground_settings``: for CheetahRun 60M
steps, 2,048 envs, 16 epochs, γ 0.995, lr 1e-3), and Brax's trainer gets Playground's env
wrapped by Playground's ``wrap_for_brax_training``, as Playground trains it.

Both trainers get the same samples per update, split into the same number of minibatches:
Brax collects ``batch_size · num_minibatches`` sequences of ``unroll_length`` steps per
update; ours collects ``num_envs × unroll_length`` steps, with ``unroll_length =
brax_unroll · brax_batch · brax_minibatches / num_envs``, and (for the oracle) cuts them
into sequences of Brax's unroll length, so a minibatch holds the same number of the same
kind of sequences, and computes GAE within windows of that length (``advantage_horizon``),
as Brax does within each unroll. Brax's discount, learning rate, epochs and reward scaling
are ours too (``brax_ppo.matching_overrides``); the other PPO settings are our ``gpu``
preset (no entropy bonus since 2026-12-14).

Writes one learning curve CSV per run (reward vs env steps), a JSON summary with device,
jax version, date and configs, and prints a short table last. Each run's results are
written as soon as it finishes, so a run cut short still leaves the earlier ones.

Rewards are the same statistic for all three: the mean return of one full episode in each
of 128 fresh evaluation envs with sampled actions (Brax's default evaluator; ours under
the run's own corruption). Our curves also keep the training-episode return, which
over-weights short failed episodes and is not comparable to Brax's number.

Steps/s: ours = all env steps / the compiled call's wall time (evaluations included);
Brax's = steps of its epochs after the first / their training wall time (no compilation,
no evaluation; ``steps_per_s_with_eval`` includes evaluations): see ``benchmarks/brax_ppo.py``.
Run from the repository root (``python -m``, or with the root on PYTHONPATH): the Brax
runner lives in ``benchmarks/``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import time

import jax
import numpy as np

# bippo_jax before any JAX computation: its import sizes XLA's CPU thread pool.
from benchmarks import brax_ppo, report
from bippo_jax.config import PLAYGROUND_PREFIX, make_config, parse_overrides
from bippo_jax.envs import is_playground
from bippo_jax.run_io import Progress, best_episode_return
from bippo_jax.train import make_train


def write_curve(path: str, steps, rewards, train_rewards=None) -> None:
    """CSV of eval reward vs env steps (plus our training-episode return where we have it)."""
    columns = [np.asarray(steps).tolist(), np.asarray(rewards).tolist()]
    header = ["env_steps", "eval_reward"]
    if train_rewards is not None:
        columns.append(np.asarray(train_rewards).tolist())
        header.append("train_episode_return")
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(zip(*columns, strict=True))


def run_ours(name: str, overrides: dict, out: str, device_turn=contextlib.nullcontext) -> dict:
    """Compiles and runs one of our configs; ``device_turn()`` wraps the timed call only."""
    config = make_config(overrides)
    progress = Progress(config.num_updates, config.steps_per_update, config.log_every)
    train_fn = make_train(config, progress_fn=progress)
    key = jax.random.PRNGKey(config.seed)
    start = time.perf_counter()
    compiled = train_fn.lower(key).compile()
    compile_s = time.perf_counter() - start
    print(f"[{name}] compiled in {compile_s:.1f} s", flush=True)
    with device_turn():
        start = time.perf_counter()
        _, metrics = compiled(key)
        metrics = jax.tree.map(np.asarray, jax.block_until_ready(metrics))
        train_s = time.perf_counter() - start
    progress.flush()
    steps = config.num_updates * config.steps_per_update
    write_curve(f"{out}/{name}_curve.csv", metrics["env_steps"], metrics["eval_return"], metrics["episode_return"])
    return {
        "name": name,
        "config": config.to_dict(),
        "env_steps": steps,
        "compile_s": compile_s,
        "train_s": train_s,
        "steps_per_s": steps / train_s,
        "eval_steps": metrics["env_steps"].tolist(),
        "eval_reward": metrics["eval_return"].tolist(),
        "final_reward": float(metrics["eval_return"][-1]),
        "best_reward": float(metrics["eval_return"].max()),
        "final_train_episode_return": float(metrics["episode_return"][-1]),
        "best_train_episode_return": best_episode_return(metrics),
        "final_imputation_mse": float(metrics["imputation_mse"][-1]),
        "finite": bool(all(np.all(np.isfinite(v)) for v in metrics.values())),
    }


def brax_settings(args: argparse.Namespace) -> dict:
    """Brax's PPO settings: the published ones for ``args.env`` (Playground's for
    ``playground:<Task>``, ``brax_ppo.playground_settings``; Brax's Ant settings otherwise),
    with the sizes given on the command line on top."""
    if is_playground(args.env):
        base = brax_ppo.playground_settings(args.env.removeprefix(PLAYGROUND_PREFIX))
    else:
        base = {**brax_ppo.PUBLISHED_ANT, "num_timesteps": 10_000_000, "num_evals": 10}
    given = {
        "num_timesteps": args.steps,
        "num_evals": args.brax_num_evals,
        "episode_length": args.episode_length,
        "unroll_length": args.brax_unroll_length,
        "num_minibatches": args.brax_num_minibatches,
        "num_envs": args.num_envs,
        "batch_size": args.brax_batch_size,
        "num_eval_envs": args.num_eval_envs,
        "seed": args.brax_seed,
    }
    return {"num_eval_envs": 128, **base, **{k: v for k, v in given.items() if v is not None}}


def run_brax(env: str, settings: dict, out: str) -> dict:
    start = time.perf_counter()

    def progress(step, metrics):
        # The elapsed time shows Brax's warm-up: with evaluations it compiles its evaluator
        # three times and its epoch twice before the steady state (ant_reference_v7/README.md).
        reward = float(metrics["eval/episode_reward"])
        print(f"brax step {step:>11,}  eval reward {reward:9.2f}  at {time.perf_counter() - start:6.1f} s", flush=True)

    result = brax_ppo.train(env, settings, run_evals=True, on_progress=progress)
    write_curve(f"{out}/brax_ppo_curve.csv", result.pop("curve_steps"), result.pop("curve_rewards"))
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="ant", help="a Brax task or playground:<Task>")
    # Unset sizes come from the reference's published settings (brax_settings).
    parser.add_argument("--steps", type=int, help="env steps per run (Ant: 10M; Playground: its config's)")
    parser.add_argument("--num-envs", type=int)
    parser.add_argument("--episode-length", type=int)
    parser.add_argument("--brax-unroll-length", type=int)
    parser.add_argument("--brax-batch-size", type=int)
    parser.add_argument("--brax-num-minibatches", type=int)
    parser.add_argument("--brax-num-evals", type=int)
    parser.add_argument("--brax-seed", type=int, help="Brax's PPO's seed")
    parser.add_argument("--eval-every", type=int, default=3, help="our updates between evaluations")
    parser.add_argument("--num-eval-envs", type=int)
    parser.add_argument("--bi-seq-len", type=int, default=16, help="BI-PPO's re-filtered sequence length")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="extra config override for our runs"
    )
    parser.add_argument("--out", default="experiments/results/ant_reference")
    parser.add_argument("--only", default="bi,ppo,brax", help="comma-separated subset of bi,ppo,brax")
    args = parser.parse_args(argv)
    settings = brax_settings(args)
    try:
        common = brax_ppo.matching_overrides(args.env, settings, args.eval_every)
    except ValueError as e:
        parser.error(str(e))
    os.makedirs(args.out, exist_ok=True)
    common.update(parse_overrides(args.set))
    bi = {**common, "method": "bi", "mechanism": "mar", "eta": 0.3, "seq_len": args.bi_seq_len}
    oracle = {**common, "method": "ppo", "eta": 0.0, "seq_len": settings["unroll_length"]}
    runs = {
        "bi": lambda: run_ours("bi_ppo_eta0.3", bi, args.out),
        "ppo": lambda: run_ours("oracle_ppo_clean", oracle, args.out),
        "brax": lambda: run_brax(args.env, settings, args.out),
    }
    summary = {
        "env": args.env,
        **report.run_header(),
        "runs": [],
    }
    for name in args.only.split(","):
        try:
            result = runs[name]()
        except Exception as e:  # keep the other runs' results
            result = {"name": name, "error": f"{type(e).__name__}: {e}"}
        summary["runs"].append(result)
        with open(f"{args.out}/summary.json", "w") as f:
            json.dump(summary, f, indent=2)
    steps, envs = settings["num_timesteps"], settings["num_envs"]
    print(f"\n{summary['device']}, jax {summary['jax']}, {args.env}, {steps:,} env steps, {envs} envs")
    print(f"{'run':<18}{'steps/s':>12}{'compile s':>11}{'final':>10}{'best':>10}")
    for r in summary["runs"]:
        if "error" in r:
            print(f"{r['name']:<18} ERROR {r['error'][:200]}")
            continue
        print(
            f"{r['name']:<18}{r['steps_per_s']:>12,.0f}{r['compile_s']:>11.1f}{r['final_reward']:>10.1f}"
            f"{r['best_reward']:>10.1f}"
        )


if __name__ == "__main__":
    main()
