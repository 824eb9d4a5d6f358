"""MJX's line search as a while loop against MJX's scan: the same physics? how much faster?

    python -m benchmarks.mjx_linesearch --task hopper --envs 64 --steps 300 --out linesearch.json

Steps one task's batched env (``bippo_jax.envs.make_env``, auto-reset included) under uniform
random actions, once with each line-search form (``bippo_jax.mjx_linesearch``), from the same
keys, in one process: seconds per env step of each compiled rollout (the best of
``--repeats``), whether the two trajectories (q, qd, reward, done) are bit-equal and their
largest difference, and the histogram of line-search iterations per search under the while
form (the scan form always pays ``opt.ls_iterations``; a batch's while loop pays its
longest search).
"""

from __future__ import annotations

import collections
import time

import jax
import numpy as np

from benchmarks import measure, report
from bippo_jax import envs, mjx_linesearch


def mjx_model(env):
    """The MJX model the env steps (Brax's ``sys``, Playground's ``mjx_model``): its options
    are the ones the solver reads (Brax sets Ant's after loading the MjModel)."""
    return env.sys if hasattr(env, "sys") else env.mjx_model


def trajectory(state):
    """What the two forms' rollouts are compared on, per step."""
    return state.pipeline_state.q, state.pipeline_state.qd, state.reward, state.done


def make_rollout(env, num_envs: int, num_steps: int):
    """A jitted function key -> (q, qd, reward, done) per step, under uniform random actions."""
    return jax.jit(measure.random_action_rollout(env, num_envs, num_steps, trajectory))


def time_rollout(fn, key, repeats: int) -> tuple[float, float, tuple]:
    """(compile + first run s, best run s, the outputs)."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn(key))
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(key))
        best = min(best, time.perf_counter() - start)
    return first, best, out


def iteration_counts(env, num_envs: int, num_steps: int, key) -> dict[int, int]:
    """How many iterations each line search of the rollout took (while form), as a histogram."""
    counts = collections.Counter()

    def counted(cond_fun, body_fun, init_val, max_iter):
        out = mjx_linesearch.while_loop(cond_fun, body_fun, init_val, max_iter)
        jax.debug.callback(lambda n: counts.update(np.asarray(n).ravel().tolist()), out.ls_iter)
        return out

    with mjx_linesearch.using(counted):
        jax.block_until_ready(make_rollout(env, num_envs, num_steps)(key))
    return dict(sorted(counts.items()))


def compare(task: str, num_envs: int, num_steps: int, repeats: int, seed: int = 0) -> dict:
    env = envs.make_env(task)
    key = jax.random.key(seed)
    rows, outputs = {}, {}
    for form, loop in (("scan", mjx_linesearch.mjx_scan()), ("while", mjx_linesearch.while_loop_scan)):
        with mjx_linesearch.using(loop):
            first, best, outputs[form] = time_rollout(make_rollout(env, num_envs, num_steps), key, repeats)
        rows[form] = {"compile_and_first_s": first, "run_s": best, "s_per_env_step": best / num_steps}
    diffs = {}
    for name, a, b in zip(["q", "qd", "reward", "done"], outputs["scan"], outputs["while"], strict=True):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        diffs[name] = {"bit_equal": bool(np.array_equal(a, b)), "max_abs_diff": float(np.max(np.abs(a - b)))}
    histogram = iteration_counts(env, num_envs, num_steps, key)
    searches = sum(histogram.values())
    return {
        "task": task,
        "num_envs": num_envs,
        "num_steps": num_steps,
        "ls_iterations": int(mjx_model(env).opt.ls_iterations),
        "forms": rows,
        "speedup": rows["scan"]["run_s"] / rows["while"]["run_s"],
        "trajectories": diffs,
        "ls_iterations_histogram": histogram,
        "ls_iterations_mean": sum(k * v for k, v in histogram.items()) / max(searches, 1),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = report.env_tool_parser(__doc__, envs=64, steps=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    report.require_positive(parser, args, "envs", "steps", "repeats")
    result = {**report.run_header(), **compare(args.task, args.envs, args.steps, args.repeats)}
    for form, row in result["forms"].items():
        print(f"{args.task} {form:5s}: {row['s_per_env_step'] * 1e3:.3f} ms an env step ({args.envs} envs)")
    equal = all(d["bit_equal"] for d in result["trajectories"].values())
    print(
        f"while/scan speedup {result['speedup']:.2f}x; trajectories bit-equal: {equal}; "
        f"line-search iterations mean {result['ls_iterations_mean']:.2f} of {result['ls_iterations']}"
    )
    report.write_summary(args.out, result)
    return result


if __name__ == "__main__":
    main()
