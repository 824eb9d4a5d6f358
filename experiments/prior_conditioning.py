"""Can float32 condition on BI-PPO's predicted beliefs? Σ̃'s spectrum, run by run, from a saved grid state.

    python -m experiments.prior_conditioning STATE_DIR/inverted_double_pendulum_bi [--out F.json]

For each run of a BI program saved by ``experiments.sweep --state`` (its latest checkpoint),
predicts b̃ = f(b, a = 0) from every environment's carried belief b with the run's own
parameters, and reports the eigenvalues λ of Σ̃ (the median over environments of the
smallest and the largest), the condition number, and the fraction of environments whose
smallest λ lies below the update's jitter (``belief.update_jitter``, every dimension
observed). With Σε = 0 the jitter is the update's only noise, and along an eigenvector with
λ below it the posterior keeps out jitter / (λ + jitter) of the innovation: the filter stops
following an exact observation there, and a Cholesky factor of S is near failure
(a condition number beyond float32's 1/eps ≈ 8 · 10⁶). The action is 0, not the one taken:
Σ̃'s spectrum, not its mean, is what this measures. A non-finite belief is reported as such.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax.belief import Belief, is_finite, update_jitter
from bippo_jax.checkpoint import CheckpointError
from experiments.model_check import load_bi_program


def spectrum(covs: np.ndarray) -> dict[str, float]:
    """Of prior covariances [N, D, D] (every dimension observed): medians over N of the
    smallest and largest eigenvalue, the median condition number, and the fraction of the N
    whose smallest eigenvalue is below the update's jitter."""
    covs = np.asarray(covs, np.float64)
    eig = np.linalg.eigvalsh(covs)
    diag = jnp.asarray(np.diagonal(covs, axis1=1, axis2=2), jnp.float32)
    jitter = np.asarray(jax.vmap(lambda d: update_jitter(d, jnp.ones(d.shape, jnp.float32)))(diag), np.float64)
    return {
        "min_eig": float(np.median(eig[:, 0])),
        "max_eig": float(np.median(eig[:, -1])),
        "condition": float(np.median(eig[:, -1] / np.maximum(eig[:, 0], np.finfo(np.float64).tiny))),
        "below_jitter": float(np.mean(eig[:, 0] < jitter)),
    }


def program_spectra(program_dir: str) -> list[dict]:
    """One row per run of the BI program saved in ``program_dir``: its (η, σ, seed) and ``spectrum``."""
    _, protocol, grid, carry, update = load_bi_program(program_dir, "the conditioning check")
    rows = []
    for index, (eta, sigma, seed) in enumerate(grid):
        state = jax.tree.map(lambda x, i=index: jnp.asarray(x[i]), carry.state)
        beliefs = state.env.agent_state
        row = {"run": index, "eta": eta, "sigma": sigma, "seed": seed, "update": update}
        if not bool(is_finite(beliefs)):
            rows.append(row | {"finite": False})
            continue
        covs = predicted_covariances(protocol.agent, state.params, beliefs.mean, beliefs.cov)
        rows.append(row | {"finite": True} | spectrum(covs))
    return rows


def predicted_covariances(agent, params, means: jax.Array, covs: jax.Array) -> np.ndarray:
    """Σ̃ [N, D, D] of f(b, a = 0) for the beliefs b = N(means[n], covs[n]) under ``params``."""
    dim, action_dim = means.shape[-1], agent.action_dim
    predict, _ = agent.imputer.predict_fn(params["imputer"], dim, agent.first_layer_fn(params))
    prior = jax.vmap(lambda m, c: predict(Belief(m, c), jnp.zeros(action_dim)))(means, covs)
    return np.asarray(prior.cov)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("program_dir", help="a BI program's folder of a sweep --state (holds checkpoints/)")
    parser.add_argument("--out", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    try:
        rows = program_spectra(args.program_dir)
    except (ValueError, FileNotFoundError, CheckpointError) as error:
        print(f"prior_conditioning: {error}", file=sys.stderr)
        return 2
    print("run    η    σ  seed   min λ     max λ     condition  below jitter")
    for r in rows:
        if not r["finite"]:
            print(f"{r['run']:>3} {r['eta']:>4} {r['sigma']:>4} {r['seed']:>4}   (belief not finite)")
            continue
        print(
            f"{r['run']:>3} {r['eta']:>4} {r['sigma']:>4} {r['seed']:>4}   {r['min_eig']:.2e}  {r['max_eig']:.2e}"
            f"  {r['condition']:.1e}    {r['below_jitter']:.2f}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
