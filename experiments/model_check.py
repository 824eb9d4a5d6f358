"""Is BI-PPO's transition model better than persistence on the states it is judged on?

    python -m experiments.model_check --state /tmp/sweep_state/ant_bi --groups pos:0:13,vel:13:27

For a BI program that ``experiments.sweep --state`` saved, each run's best parameters (the
ones the protocol executes and scores) and final parameters act for ``--steps`` steps in
``--envs`` environments under the run's own corruption setting, once with the policy mean
(as evaluation acts) and once sampling (as training acts). Over the components i and steps t
where x_{t−1,i} and x_{t,i} were both observed within one episode, in normalized units:

    model        mean (μ̃_t,i − s_t,i)²     μ̃_t = f^μ(μ_{t−1}, a_{t−1}), the filter's prior mean
    persistence  mean (s_{t−1,i} − s_t,i)²   what ``fa`` predicts from a value seen last step
    zero         mean s_t,i²                 the normalizer's mean

and, over the components missing at t, the imputations themselves on the same steps:

    prior        mean (μ̃_t,i − s_t,i)²       the model's prediction, before x_t's observed part
    prior var    mean Σ̃_t,ii                 the variance the model claims for it (≈ prior if calibrated)
    belief       mean (μ_t,i − s_t,i)²       BI's posterior mean, what its policy acts on
    fill         mean (ŝ_t,i − s_t,i)²       ``fa``'s last observed value (0 before any)

(prior → belief is what the update's cross-covariance Σ̃_{i,o} does to a missing component:
μ_i = μ̃_i + Σ̃_{i,o} (Σ̃_{o,o} + Σε)⁻¹ (x_o − μ̃_o)).

(the sweep's imputation MSE compares each method on its own episodes; this compares BI's
belief with FA's rule on BI's episodes).

A model that is worse than persistence on the deterministic episodes while better on the
sampled ones was trained on states that evaluation does not visit: its belief is then no
better an imputation than the last observed value (Ant, CPU sweep of 2026-12-21,
``results/sweep_cpu_ant/model_check.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax.belief import predict_prior
from bippo_jax.checkpoint import CheckpointError
from bippo_jax.methods.base import StepInput
from bippo_jax.methods.fill_adjacent import FillAdjacentImputer
from bippo_jax.rollout import Corruption, env_step, reset

KINDS = ("model", "persistence", "zero")  # one-step predictions
MISSING_KINDS = ("prior", "prior_var", "belief", "fill")  # imputations of missing components


def _rollout_inputs(env, agent, params, norm, setting: Corruption, key, num_envs: int, steps: int, deterministic: bool):
    """(the agent's StepInput [T, B, ...], its state before and after each step [T, B, ...])."""
    k_reset, k_steps = jax.random.split(key)
    carry = reset(env, agent, params, k_reset, num_envs, setting)

    def step(carry, k):
        before = carry.agent_state
        carry, (transition, _) = env_step(env, agent, params, norm, setting, carry, k, deterministic=deterministic)
        return carry, (transition.inp, before, carry.agent_state)

    return jax.lax.scan(step, carry, jax.random.split(k_steps, steps))[1]


rollout_inputs = jax.jit(_rollout_inputs, static_argnums=(0, 1, 6, 7, 8))


def _priors(agent, params, inputs: StepInput, previous) -> tuple[jax.Array, jax.Array]:
    """(μ̃_t, diag Σ̃_t) [T, B, D] for every recorded step: the filter's prediction from b_{t−1}
    and a_{t−1} (b̃_1 at an episode's first step)."""
    obs_dim = inputs.obs.shape[-1]
    predict, initial = agent.imputer.predict_fn(params["imputer"], obs_dim, agent.first_layer_fn(params))

    def one(prev, prev_action, is_first):
        prior = predict_prior(predict, initial, prev, prev_action, is_first)
        return prior.mean, jnp.diagonal(prior.cov)

    return jax.vmap(jax.vmap(one))(previous, inputs.prev_action, inputs.is_first)


priors = jax.jit(_priors, static_argnums=0)


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if values.size else float("nan")  # nothing scored: NaN, no warning


def fill_adjacent(inputs: StepInput) -> np.ndarray:
    """``fa``'s imputation ŝ_t [T, B, D] of recorded (normalized) inputs: its own step, scanned."""
    imputer = FillAdjacentImputer()
    step = jax.vmap(imputer.step, in_axes=(None, 0, 0, None, None))

    def one(state, inp):
        state, _ = step({}, state, inp, None, None)
        return state, state

    fields = dict(obs=inputs.obs, mask=inputs.mask, is_first=inputs.is_first)
    seen = StepInput(clean_obs=None, prev_action=None, key=None, **fields)  # all fa reads
    return np.asarray(jax.lax.scan(one, jnp.zeros(inputs.obs.shape[1:]), seen)[1])


def one_step_errors(
    inputs: StepInput, prior_mean, prior_var, posterior_mean, groups: dict[str, slice]
) -> dict[str, dict[str, float]]:
    """{group: {kind: mean squared error, "count" / "missing_count": scored components}}
    (see the module doc)."""
    clean, mask, first = (np.asarray(x) for x in (inputs.clean_obs, inputs.mask, inputs.is_first))
    prior_mean, posterior_mean = np.asarray(prior_mean), np.asarray(posterior_mean)
    missing = ~mask
    imputations = {
        "prior": (prior_mean - clean) ** 2,
        "prior_var": np.asarray(prior_var),
        "belief": (posterior_mean - clean) ** 2,
        "fill": (fill_adjacent(inputs) - clean) ** 2,
    }
    # both observed, and t is not an episode's first step (s_{t−1} then belongs to another episode)
    scored = mask[1:] & mask[:-1] & ~first[1:, :, None]
    now = clean[1:]
    errors = {"model": (prior_mean[1:] - now) ** 2, "persistence": (clean[:-1] - now) ** 2, "zero": now**2}
    out = {}
    for name, dims in groups.items():
        chosen = scored[..., dims]
        out[name] = {kind: _mean(err[..., dims][chosen]) for kind, err in errors.items()}
        out[name]["count"] = int(chosen.sum())
        chosen = missing[..., dims]
        out[name] |= {kind: _mean(err[..., dims][chosen]) for kind, err in imputations.items()}
        out[name]["missing_count"] = int(chosen.sum())
    return out


def parse_groups(text: str, obs_dim: int) -> dict[str, slice]:
    """``"pos:0:13,vel:13:27"`` -> {"pos": slice(0, 13), ...}; "" -> {"all": every dimension}."""
    if not text:
        return {"all": slice(0, obs_dim)}
    groups = {}
    for part in text.split(","):
        fields = part.split(":")
        if len(fields) != 3 or not fields[1].isdigit() or not fields[2].isdigit():
            raise ValueError(f"--groups entry {part!r} is not NAME:START:STOP (e.g. vel:13:27)")
        start, stop = int(fields[1]), int(fields[2])
        if not 0 <= start < stop <= obs_dim:
            raise ValueError(f"--groups entry {part!r}: need 0 <= START < STOP <= {obs_dim} (the observation size)")
        groups[fields[0]] = slice(start, stop)
    return groups


def load_bi_program(state_dir: str, tool: str = "the model check"):
    """A BI program saved by ``experiments.sweep --state``, at its latest checkpoint: (its
    identity, its protocol, its runs [(η, σ, seed)], its vmapped carry, the checkpoint's update).
    Raises ValueError for another method's program (naming ``tool``)."""
    from bippo_jax import checkpoint
    from bippo_jax.config import make_config
    from bippo_jax.evaluate import make_protocol
    from experiments.sweep import grid_inputs

    saved = checkpoint.find(state_dir, "latest")
    if saved is None:
        raise FileNotFoundError(f"no checkpoint under {state_dir!r} (a folder of experiments.sweep --state)")
    identity = checkpoint.read_meta(saved.path)["config"]["identity"]
    config = make_config(identity["overrides"])
    if config.method != "bi":
        raise ValueError(f"{state_dir} holds a {config.method!r} program; {tool} needs method 'bi'")
    protocol = make_protocol(config, identity["num_episodes"])
    settings = [tuple(s) for s in identity["settings"]]
    grid, (keys, etas, sigmas) = grid_inputs(config.seed, settings, identity["num_seeds"])
    carry_shape = jax.eval_shape(jax.vmap(protocol.init), keys, etas, sigmas)
    carry, _, _ = checkpoint.restore(saved.path, carry_shape)
    return identity, protocol, grid, carry, saved.update


def check_program(state_dir: str, groups_text: str, runs: Sequence[int] | None, envs: int, steps: int) -> dict:
    identity, protocol, grid, carry, _ = load_bi_program(state_dir)
    runs = list(range(len(grid))) if runs is None else list(runs)
    if any(not 0 <= i < len(grid) for i in runs):
        raise ValueError(f"--runs {runs}: this program has runs 0..{len(grid) - 1}: {grid}")
    groups = parse_groups(groups_text, protocol.env.observation_size)

    rows = []
    for i in runs:
        pick = lambda tree, i=i: jax.tree.map(lambda x: jnp.asarray(x[i]), tree)  # noqa: E731
        setting = pick(carry.state.setting)
        candidates = {"best": pick(carry.best), "final": pick(carry.state)}
        for which, snap in candidates.items():
            for deterministic in (True, False):
                key = jax.random.PRNGKey(1000 + i)
                inputs, previous, posterior = rollout_inputs(
                    protocol.env, protocol.agent, snap.params, snap.norm, setting, key, envs, steps, deterministic
                )
                prior_mean, prior_var = priors(protocol.agent, snap.params, inputs, previous)
                eta, sigma, seed = grid[i]
                acting = "mean" if deterministic else "sampled"
                starts = int(np.asarray(inputs.is_first).sum())
                errors = one_step_errors(inputs, prior_mean, prior_var, posterior.mean, groups)
                rows.append(
                    dict(run=i, eta=eta, sigma=sigma, seed=seed, params=which, acting=acting)
                    | dict(episode_starts=starts, errors=errors)
                )
    best_updates = [int(np.asarray(carry.best.update)[i]) for i in runs]
    return dict(state=state_dir, identity=identity, best_update=best_updates, envs=envs, steps=steps, rows=rows)


def format_table(result: dict) -> str:
    """One markdown row per (run, parameters, acting): per group, the one-step errors
    model / persistence / zero, then the missing components' prior / prior var / belief / fill."""
    groups = list(result["rows"][0]["errors"]) if result["rows"] else []
    titles = [f"{g}: model / persistence / zero | {g} missing: prior / prior var / belief / fill" for g in groups]
    lines = ["| run (η, σ, seed) | params | acting | " + " | ".join(titles) + " |"]
    lines.append("|---|---|---|" + "---|---|" * len(groups))
    for r in result["rows"]:
        cells = []
        for g in groups:
            e = r["errors"][g]
            cells.append(" / ".join(f"{e[k]:.4f}" for k in KINDS))
            cells.append(" / ".join(f"{e[k]:.4f}" for k in MISSING_KINDS) if e["missing_count"] else "—")
        setting = f"{r['run']} ({r['eta']:g}, {r['sigma']:g}, {r['seed']})"
        lines.append(f"| {setting} | {r['params']} | {r['acting']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--state", required=True, help="one BI program's folder under experiments.sweep's --state")
    parser.add_argument("--groups", default="", help="NAME:START:STOP,... of observation dimensions (default: all)")
    parser.add_argument("--runs", default="", help="comma-separated run indices of the grid (default: every run)")
    parser.add_argument("--envs", type=int, default=4, help="environments per rollout")
    parser.add_argument("--steps", type=int, default=300, help="steps per rollout")
    parser.add_argument("--out", help="write the result as JSON here")
    args = parser.parse_args(argv)
    if args.envs <= 0 or args.steps <= 1:
        parser.error("--envs must be positive and --steps at least 2")
    try:
        runs = [int(x) for x in args.runs.split(",")] if args.runs else None
    except ValueError:
        parser.error(f"--runs {args.runs!r} is not a comma-separated list of integers")
    try:
        result: dict[str, Any] = check_program(args.state, args.groups, runs, args.envs, args.steps)
    except (ValueError, FileNotFoundError, CheckpointError) as error:
        print(f"model_check: {error}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
