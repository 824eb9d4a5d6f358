"""How far one MJX env step moves under each matrix-product precision, against float32.

    python -m benchmarks.physics_precision --task hopper --envs 256 --steps 200 --out precision.json

On recent NVIDIA GPUs XLA computes a float32 matrix product at ``DEFAULT`` precision in
TF32 (10 mantissa bits) unless told otherwise, and MJX's physics (mass matrix, constraint
Jacobians, the solver's Cholesky) is made of such products; on a CPU every precision is
float32. The tool steps the task's batched env (``envs.make_env``) ``--steps`` times under
uniform random actions at ``HIGHEST`` precision to collect states (flight, contact and falls
alike), then applies one env step to every collected state under each precision of
``--precisions`` and reports, per precision, the error of q and qd against the ``HIGHEST``
step from the same state, relative to the size of that step's change:
``‖x'_p − x'_hi‖ / ‖x'_hi − x‖`` per state (median, 90th percentile, max).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import measure, report
from bippo_jax import envs

PRECISIONS = ("default", "high", "highest")


def collect_states(env, num_envs: int, num_steps: int, key):
    """Every state of a random-action rollout, stacked: a pytree with leading [steps · envs]."""
    with jax.default_matmul_precision("highest"):
        states = jax.jit(measure.random_action_rollout(env, num_envs, num_steps))(key)
    return jax.tree.map(lambda x: x.reshape((num_steps * num_envs, *x.shape[2:])), states), num_steps * num_envs


def one_step(env, states, actions, precision: str):
    """(q, qd) after one env step from every state, the step traced under ``precision``."""
    with jax.default_matmul_precision(precision):
        after = jax.jit(env.step)(states, actions)
    return after.pipeline_state.q, after.pipeline_state.qd


def relative_errors(moved, reference, start) -> dict[str, float]:
    """‖moved − reference‖ / ‖reference − start‖ per state, summarized."""
    error = np.linalg.norm(np.asarray(moved, np.float64) - np.asarray(reference, np.float64), axis=-1)
    change = np.linalg.norm(np.asarray(reference, np.float64) - np.asarray(start, np.float64), axis=-1)
    ratio = error / np.maximum(change, 1e-12)
    return {"median": float(np.median(ratio)), "p90": float(np.percentile(ratio, 90)), "max": float(np.max(ratio))}


def step_errors(task: str, num_envs: int, num_steps: int, precisions: list[str], seed: int = 0) -> dict:
    env = envs.make_env(task)
    key_states, key_actions = jax.random.split(jax.random.key(seed))
    states, count = collect_states(env, num_envs, num_steps, key_states)
    actions = jax.random.uniform(key_actions, (count, env.action_size), minval=-1, maxval=1)
    start = (states.pipeline_state.q, states.pipeline_state.qd)
    reference = one_step(env, states, actions, "highest")
    rows = {}
    for precision in precisions:
        q, qd = one_step(env, states, actions, precision)
        rows[precision] = {
            "q": relative_errors(q, reference[0], start[0]),
            "qd": relative_errors(qd, reference[1], start[1]),
            "finite": bool(jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))),
        }
    return {"task": task, "num_states": count, "precisions": rows}


def main(argv: list[str] | None = None) -> dict:
    parser = report.env_tool_parser(__doc__, envs=256, steps=200)
    parser.add_argument("--precisions", default=",".join(PRECISIONS))
    args = parser.parse_args(argv)
    precisions = [p for p in args.precisions.split(",") if p]
    unknown = [p for p in precisions if p not in PRECISIONS]
    if unknown:
        parser.error(f"--precisions: {','.join(unknown)} not among {', '.join(PRECISIONS)}")
    report.require_positive(parser, args, "envs", "steps")
    result = {**report.run_header(), **step_errors(args.task, args.envs, args.steps, precisions)}
    for precision, row in result["precisions"].items():
        print(
            f"{args.task} {precision:8s}: one step's error / its change, q median {row['q']['median']:.2e} "
            f"max {row['q']['max']:.2e}; qd median {row['qd']['median']:.2e} max {row['qd']['max']:.2e}"
        )
    report.write_summary(args.out, result)
    return result


if __name__ == "__main__":
    main()
