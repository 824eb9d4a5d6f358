"""The reward a learning curve must clear: a task's return under actions that are noise alone.

    python -m experiments.floor --env ant                      # zero action and three noise levels
    python -m experiments.floor --env hopper --stds 0,0.6 --num-envs 64 --out /tmp/floor.json

Some tasks pay for staying alive: Brax's Ant adds a healthy reward of 1 per step and ends
an episode only when the torso leaves its height range, so a policy that outputs a = 0 and
stands still collects ~800–950 in a 1,000-step episode (some still end early from their
random initial pose), more than our CPU Ant runs reached within 2M steps (2026-12-15,
``results/cpu_ant_reference``). Below that line
a curve measures how fast an agent stops falling and stops paying the control cost of its
exploration noise, not how well it moves. This script prints the line: for each noise
level σ the mean ± std return of one episode in each of ``--num-envs`` fresh environments
(the first episode only, as our evaluation and Brax's count it), with actions
a = clip(σ ε, −1, 1), ε ~ N(0, I) — our ``gaussian`` policy with its mean at zero and
log σ = ``init_log_std`` (exp(−0.5) = 0.61 is the default) — or a = tanh(σ ε) with
``--squash tanh`` (Brax's policy).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import report
from bippo_jax import envs
from bippo_jax.config import BACKENDS, ENV_NAMES

# σ = 0 and exp(init_log_std) for init_log_std = −1.5, −1, −0.5 (our default).
DEFAULT_STDS = (0.0, math.exp(-1.5), math.exp(-1.0), math.exp(-0.5))
SQUASHES = ("clip", "tanh")


def noise_returns(env, key: jax.Array, std: jax.Array, num_envs: int, episode_length: int, squash: str = "clip"):
    """(return, length) of each env's first episode under a = squash(std · ε), each [num_envs].

    ``env`` is a batched, auto-resetting env from ``bippo_jax.envs.make_env``; steps after
    an env's first episode has ended add nothing.
    """
    k_reset, k_steps = jax.random.split(key)
    state = env.reset(jax.random.split(k_reset, num_envs))

    def step(carry, k):
        state, total, length, alive = carry
        noise = std * jax.random.normal(k, (num_envs, env.action_size))
        action = jnp.tanh(noise) if squash == "tanh" else jnp.clip(noise, -1.0, 1.0)
        state = env.step(state, action)
        total = total + alive * state.reward
        length = length + alive
        alive = alive * (1.0 - state.done)
        return (state, total, length, alive), None

    zeros = jnp.zeros((num_envs,))
    (_, total, length, _), _ = jax.lax.scan(
        step, (state, zeros, zeros, jnp.ones((num_envs,))), jax.random.split(k_steps, episode_length)
    )
    return total, length


def parse_stds(text: str) -> list[float]:
    try:
        stds = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--stds: {text!r} is not a comma-separated list of numbers") from None
    if not stds or any(not math.isfinite(s) or s < 0 for s in stds):
        raise SystemExit(f"--stds: {text!r}; each must be a finite number ≥ 0")
    return stds


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--backend", default="auto")
    p.add_argument("--stds", default=",".join(f"{s:.4g}" for s in DEFAULT_STDS), help="noise levels σ")
    p.add_argument("--squash", default="clip", help=f"one of {', '.join(SQUASHES)}")
    p.add_argument("--num-envs", type=int, default=32)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="", help="JSON file for the rows")
    args = p.parse_args(argv)
    if args.env not in ENV_NAMES:
        raise SystemExit(f"--env: unknown env {args.env!r}; allowed: {', '.join(ENV_NAMES)}")
    if args.backend not in BACKENDS:
        raise SystemExit(f"--backend: unknown backend {args.backend!r}; allowed: {', '.join(BACKENDS)}")
    if args.squash not in SQUASHES:
        raise SystemExit(f"--squash: {args.squash!r}; allowed: {', '.join(SQUASHES)}")
    for name in ("num_envs", "episode_length"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"--{name.replace('_', '-')}: {getattr(args, name)}; must be a positive integer")
    args.stds = parse_stds(args.stds)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    env = envs.make_env(args.env, args.backend, args.episode_length)
    run = jax.jit(functools.partial(noise_returns, env), static_argnums=(2, 3, 4))
    rows: list[dict[str, Any]] = []
    print(f"{args.env}: return of the first episode in each of {args.num_envs} envs, a = {args.squash}(σ ε)")
    print(f"{'σ':>8} {'mean':>10} {'std':>10} {'mean length':>12}")
    for std in args.stds:
        total, length = run(
            jax.random.PRNGKey(args.seed), jnp.float32(std), args.num_envs, args.episode_length, args.squash
        )
        row = dict(
            env=args.env,
            squash=args.squash,
            std=std,
            return_mean=float(total.mean()),
            return_std=float(total.std()),
            length_mean=float(length.mean()),
            num_envs=args.num_envs,
            episode_length=args.episode_length,
            seed=args.seed,
        )
        rows.append(row)
        print(f"{std:8.3f} {row['return_mean']:10.1f} {row['return_std']:10.1f} {row['length_mean']:12.1f}", flush=True)
    if args.out:
        meta = report.metadata({k: v for k, v in vars(args).items() if k != "out"})
        with open(args.out, "w") as f:
            json.dump(dict(meta, rows=rows), f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
