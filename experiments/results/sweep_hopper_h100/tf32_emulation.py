"""The belief update with WᵀW at TF32 (a GPU's default float32 dot) against exact float32, on the CPU.

    python experiments/results/sweep_hopper_h100/tf32_emulation.py

Random 11-dimensional priors (Hopper's D), every component observed with noise std 0.01 in
normalized units (σ = 1 at SPEC's 0.01 noise factor is of this order): counts the updates whose
posterior has a negative variance and whose log-likelihood of the true state is not finite.
"""

import jax.numpy as jnp
import numpy as np

from bippo_jax import belief


def tf32(x):
    """Rounds float32 to TF32's 10-bit mantissa (round half up on the dropped 13 bits)."""
    x = np.asarray(x, np.float32).copy()
    bits = x.view(np.uint32)
    bits += np.uint32(0x1000)
    bits &= np.uint32(0xFFFFE000)
    return x


def main(trials: int = 200, dim: int = 11) -> None:
    rng = np.random.default_rng(0)
    counts = {"exact": [0, 0], "tf32": [0, 0]}  # [negative variance, non-finite log-likelihood]
    for _ in range(trials):
        a = rng.normal(size=(dim, dim)) * rng.uniform(0.03, 0.5, size=(dim, 1))
        prior = (a @ a.T + 1e-3 * np.eye(dim)).astype(np.float32)
        mean = rng.normal(size=dim).astype(np.float32)
        state = (mean + np.linalg.cholesky(prior) @ rng.normal(size=dim)).astype(np.float32)
        noise = np.eye(dim, dtype=np.float32) * 1e-4
        obs = (state + rng.normal(size=dim) * 1e-2).astype(np.float32)
        mask = np.ones(dim, bool)
        _, exact = belief.kalman_update(mean, prior, obs, mask, noise)
        # W = L⁻¹ M Σ̃ as the library forms it (float32), then Σ = Σ̃ − WᵀW with TF32 operands
        system, m = belief._observed_system(jnp.asarray(prior + noise), jnp.asarray(mask))
        chol = np.linalg.cholesky(np.asarray(system, np.float64))
        w = np.linalg.solve(chol, np.asarray(m)[:, None] * prior).astype(np.float32)
        rounded = prior - (tf32(w.T).astype(np.float64) @ tf32(w).astype(np.float64)).astype(np.float32)
        rounded = 0.5 * (rounded + rounded.T)
        for name, cov in (("exact", np.asarray(exact)), ("tf32", rounded)):
            counts[name][0] += int(np.min(np.diag(cov)) < 0)
            nll = belief.masked_log_likelihood(
                jnp.asarray(state), jnp.ones(dim, bool), jnp.asarray(mean), jnp.asarray(cov, jnp.float32)
            )
            counts[name][1] += int(not np.isfinite(float(nll)))
    for name, (negative, nonfinite) in counts.items():
        shares = f"negative posterior variance {negative}/{trials}, non-finite log-likelihood {nonfinite}/{trials}"
        print(f"{name:>5}: {shares}")


if __name__ == "__main__":
    main()
