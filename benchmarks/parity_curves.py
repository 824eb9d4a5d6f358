"""Is there a gap between our oracle and Brax's PPO? The same task, settings and evaluation, N seeds a side.

    python -m benchmarks.parity_curves --task ant --seeds 6 --steps 20000000 --out benchmarks/results/parity-ant
    python -m benchmarks.parity_curves --task halfcheetah --seeds 6 --out benchmarks/results/parity-halfcheetah
    python -m benchmarks.parity_curves --tiny --out /tmp/parity      # CPU check (~3 minutes)

Ours: the oracle ``ppo`` on clean observations under ``preset=brax`` (Brax's PPO choices, held to
Brax's own loss and update in ``tests/test_brax_reference.py``), every seed in one vmapped program.
Brax's: ``brax.training.agents.ppo.train`` once per seed. Both take Brax's published settings for
the task (``SETTINGS``: Ant's and HalfCheetah's from Brax; Brax publishes no PPO settings for Hopper,
so Hopper takes Ant's) laid out alike (``brax_ppo.matching_overrides``), and both are scored the way
Brax's trainer scores itself: ``num_eval_envs`` fresh envs, one episode each, sampled actions, at
the same env steps (Brax's ``num_evals`` epochs; ours every ``eval_every`` = one epoch's updates).

Writes into ``--out``: ``curves.csv`` (``task, impl, seed, env_steps, eval_reward``, ``impl`` one
of ``ours``, ``brax``), ``gap.csv`` (per shared checkpoint: each side's mean, ours − Brax with a
bootstrap 95% interval over seeds and its verdict, and a two-sided Mann–Whitney U p-value),
``summary.json`` (device, commit, settings, the gap over the last third of training) and
``curves.png`` (mean ± 1 std over seeds).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

# bippo_jax before any JAX computation: its import sizes XLA's CPU thread pool.
from benchmarks import brax_ppo, report
from bippo_jax.config import make_config
from bippo_jax.train import make_train
from experiments import stats

SETTINGS = {
    "ant": brax_ppo.PUBLISHED_ANT,
    "hopper": brax_ppo.PUBLISHED_ANT,
    "halfcheetah": brax_ppo.PUBLISHED_HALFCHEETAH,
}
# --tiny: a few updates of the cheapest task on the CPU, enough to check the whole path.
TINY = dict(num_envs=8, batch_size=8, unroll_length=4, num_minibatches=2, num_updates_per_batch=1, num_eval_envs=4)


def brax_settings(task: str, steps: int, num_evals: int, tiny: bool = False) -> dict:
    """Brax's ``train`` arguments: the task's published settings with ``steps`` (rounded so
    that every one of the ``num_evals − 1`` epochs holds whole updates) and ``num_evals``."""
    settings = {**SETTINGS.get(task, brax_ppo.PUBLISHED_ANT), **(TINY if tiny else {})}
    per_update = brax_ppo.steps_per_update(settings)
    updates_per_epoch = max(1, round(steps / ((num_evals - 1) * per_update)))
    if tiny:
        settings["episode_length"] = 50
    return {**settings, "num_timesteps": updates_per_epoch * (num_evals - 1) * per_update, "num_evals": num_evals}


def epoch_updates(settings: dict) -> int:
    """Updates between two of Brax's evaluations (its ``num_training_steps_per_epoch``)."""
    return settings["num_timesteps"] // ((settings["num_evals"] - 1) * brax_ppo.steps_per_update(settings))


def run_ours(task: str, settings: dict, seeds: int) -> tuple[list[dict], dict]:
    """Our oracle, all seeds in one vmapped program: curve rows and timings."""
    every = epoch_updates(settings)
    config = make_config(
        {**brax_ppo.matching_overrides(task, settings, every, preset="brax"), "method": "ppo", "eta": 0.0}
    )
    train_fn = make_train(config)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seeds))
    program = jax.jit(jax.vmap(lambda key: train_fn.program(key, jnp.float32(0.0), jnp.float32(0.0))[1]))
    start = time.perf_counter()
    compiled = program.lower(keys).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    metrics = jax.tree.map(np.asarray, jax.block_until_ready(compiled(keys)))
    train_s = time.perf_counter() - start
    evaluated = np.arange(every, config.num_updates + 1, every) - 1  # after each epoch's last update
    rows = [
        dict(
            task=task,
            impl="ours",
            seed=s,
            env_steps=int(metrics["env_steps"][s, u]),
            eval_reward=float(metrics["eval_return"][s, u]),
        )
        for s in range(seeds)
        for u in evaluated
    ]
    return rows, {"compile_s": compile_s, "train_s": train_s, "config": config.to_dict()}


def run_brax(task: str, settings: dict, seeds: int) -> tuple[list[dict], list[dict]]:
    """Brax's PPO once per seed: curve rows (its evaluations after step 0) and each run's timings."""
    rows, runs = [], []
    for seed in range(seeds):
        result = brax_ppo.train(task, {**settings, "seed": seed}, run_evals=True)
        for step, reward in zip(result.pop("curve_steps")[1:], result.pop("curve_rewards")[1:], strict=True):
            rows.append(dict(task=task, impl="brax", seed=seed, env_steps=int(step), eval_reward=float(reward)))
        runs.append({k: result[k] for k in ("steps_per_s", "compile_s", "total_s")})
    return rows, runs


def shared_steps(rows: list[dict]) -> list[int]:
    """The env steps at which both sides evaluated, in order."""
    ours, brax = ({r["env_steps"] for r in rows if r["impl"] == impl} for impl in ("ours", "brax"))
    return sorted(ours & brax)


def gap(rows: list[dict]) -> list[dict]:
    """Per env step that both sides evaluated: means, ours − Brax [bootstrap 95%] and a rank test."""
    from scipy.stats import mannwhitneyu

    by = {}
    for r in rows:
        by.setdefault((r["env_steps"], r["impl"]), []).append(r["eval_reward"])
    out = []
    for step in shared_steps(rows):
        ours, brax = by[(step, "ours")], by[(step, "brax")]
        difference, low, high, verdict = stats.difference(ours, brax)
        p = float(mannwhitneyu(ours, brax, alternative="two-sided").pvalue) if len(ours) > 1 < len(brax) else math.nan
        out.append(
            dict(
                env_steps=step,
                ours=float(np.mean(ours)),
                brax=float(np.mean(brax)),
                difference=difference,
                ci_low=low,
                ci_high=high,
                verdict=verdict,
                mann_whitney_p=p,
            )
        )
    return out


def late_gap(rows: list[dict]) -> dict:
    """Each seed's mean over the last third of the shared checkpoints, ours − Brax, as ``gap`` rows."""
    steps = shared_steps(rows)
    late = set(steps[-max(1, len(steps) // 3) :])
    per_seed = {}
    for r in rows:
        if r["env_steps"] in late:
            per_seed.setdefault((r["impl"], r["seed"]), []).append(r["eval_reward"])
    means = [
        dict(task="", impl=impl, seed=seed, env_steps=-1, eval_reward=float(np.mean(v)))
        for (impl, seed), v in per_seed.items()
    ]
    (result,) = gap(means)
    return {**result, "env_steps": sorted(late)}


def write_outputs(out: str, rows: list[dict], summary: dict) -> dict:
    """Writes the folder's files; returns ``summary`` with the late-training gap added."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "curves.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["task", "impl", "seed", "env_steps", "eval_reward"])
        writer.writeheader()
        writer.writerows(rows)
    table = gap(rows)
    with open(os.path.join(out, "gap.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]) if table else ["env_steps"])
        writer.writeheader()
        writer.writerows(table)
    summary = {**summary, "late_gap": late_gap(rows) if table else None}
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    plot(out, rows, summary["task"])
    return summary


def plot(out: str, rows: list[dict], task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for impl, color in (("ours", "C0"), ("brax", "C1")):
        steps = sorted({r["env_steps"] for r in rows if r["impl"] == impl})
        values = [[r["eval_reward"] for r in rows if r["impl"] == impl and r["env_steps"] == s] for s in steps]
        mean, std = np.array([np.mean(v) for v in values]), np.array([np.std(v) for v in values])
        seeds = len(values[0]) if values else 0
        ax.plot(steps, mean, color=color, label=f"{impl} ({seeds} seeds)")
        ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2)
    ax.set(xlabel="env steps", ylabel="evaluation reward (sampled actions)", title=f"{task}: ours vs Brax's PPO")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "curves.png"), dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="ant", help=f"one of {', '.join(SETTINGS)} (others take Ant's settings)")
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--steps", type=int, help="env steps per run (default 20M; the tiny check: a few updates)")
    parser.add_argument("--num-evals", type=int, default=21, help="Brax's num_evals: evaluations incl. step 0")
    parser.add_argument("--only", default="ours,brax", help="comma-separated subset of ours,brax")
    parser.add_argument("--tiny", action="store_true", help="inverted_pendulum at tiny sizes: the CPU check")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.num_evals < brax_ppo.WARMUP_EPOCHS + 2:
        parser.error(f"--seeds must be >= 1 and --num-evals >= {brax_ppo.WARMUP_EPOCHS + 2}")
    task = "inverted_pendulum" if args.tiny else args.task
    steps = args.steps or (1 if args.tiny else 20_000_000)  # tiny: one update an epoch
    settings = brax_settings(task, steps, args.num_evals, args.tiny)
    summary = {**report.run_header(), "task": task, "seeds": args.seeds, "brax_settings": settings}
    rows = []
    if "ours" in args.only:
        ours, summary["ours"] = run_ours(task, settings, args.seeds)
        rows += ours
        write_outputs(args.out, rows, summary)  # kept if Brax's runs are cut short
    if "brax" in args.only:
        brax, summary["brax"] = run_brax(task, settings, args.seeds)
        rows += brax
    late = write_outputs(args.out, rows, summary)["late_gap"] or {}
    print(
        json.dumps(
            {k: late.get(k) for k in ("ours", "brax", "difference", "ci_low", "ci_high", "verdict", "mann_whitney_p")}
        )
    )


if __name__ == "__main__":
    main()
