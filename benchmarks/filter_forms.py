"""The belief update's formulations timed alone, at the trainer's batch shapes.

    python -m benchmarks.filter_forms [--dim 27] [--batches 640,10240] [--out FILE.json]

For each batch size B (the update's minibatch of sequences, 640 at the headline layout, and
all its steps at once, 10240, as the replay's gradient pass sees them) and each form, two
compiled programs on random well-posed inputs (Σ̃ = G Gᵀ + 0.01 I, Σε = 0.05 I, 30% missing):

- ``forward``: vmap over B of (μ, Σ, log p) = condition(μ̃, Σ̃, x, w, Σε);
- ``gradient``: the gradient of Σ log p + Σ μ² + Σ Σ with respect to G and μ̃, as the
  model loss sees it.

Forms (``kalman_update``): ``whitened`` (``belief.condition``: one Cholesky factor of the
observed block and one triangular solve), ``joseph`` (``belief.condition_joseph``: the
explicit gain and the Joseph form), ``sequential`` (D scalar updates under a rolled
``lax.scan``) and ``sequential_unrolled`` (the same, unrolled into straight-line code).
Times are the median of 20 calls after a warm-up, in microseconds per call; compile
seconds are kept too. Every form's outputs are compared with the first form's (max abs
difference, float32) so that a fast wrong form shows up in the same table.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax.belief import KALMAN_FORMS, condition_in_form, condition_sequential

FORMS = {
    **{
        form: lambda mean, cov, obs, mask, var, form=form: condition_in_form(form, mean, cov, obs, mask, jnp.diag(var))
        for form in KALMAN_FORMS
    },
    "sequential_unrolled": lambda mean, cov, obs, mask, var: condition_sequential(
        mean, cov, obs, mask, var, unroll=True
    ),
}


def inputs(batch: int, dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    chol = np.tril(rng.normal(size=(batch, dim, dim))) * 0.3 / np.sqrt(dim)
    mean = rng.normal(size=(batch, dim))
    mask = rng.uniform(size=(batch, dim)) >= 0.3
    obs = (mean + rng.normal(size=(batch, dim)) * 0.3) * mask
    var = np.full((dim,), 0.05)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return f32(mean), f32(chol), f32(obs), jnp.asarray(mask), f32(var)


def programs(form):
    fn = FORMS[form]

    def covariance(chol):
        return chol @ jnp.swapaxes(chol, -1, -2) + 0.01 * jnp.eye(chol.shape[-1])

    def forward(mean, chol, obs, mask, var):
        return jax.vmap(fn, in_axes=(0, 0, 0, 0, None))(mean, covariance(chol), obs, mask, var)

    def loss(mean, chol, obs, mask, var):
        new_mean, new_cov, log_lik = forward(mean, chol, obs, mask, var)
        return jnp.sum(log_lik) + jnp.sum(new_mean**2) + jnp.sum(new_cov)

    return jax.jit(forward), jax.jit(jax.grad(loss, argnums=(0, 1)))


def time_call(compiled, args, calls: int = 20) -> float:
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def measure(dim: int, batches: list[int], forms: list[str]) -> list[dict]:
    rows = []
    for batch in batches:
        args = inputs(batch, dim)
        reference = None
        for form in forms:
            for kind, program in zip(("forward", "gradient"), programs(form), strict=True):
                start = time.perf_counter()
                compiled = program.lower(*args).compile()
                compile_s = time.perf_counter() - start
                out = compiled(*args)
                if kind == "forward" and reference is None:
                    reference = out
                diff = None
                if kind == "forward" and reference is not None:
                    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(out, reference, strict=True))
                seconds = time_call(compiled, args)
                rows.append(
                    {
                        "form": form,
                        "program": kind,
                        "batch": batch,
                        "dim": dim,
                        "us_per_call": seconds * 1e6,
                        "compile_s": compile_s,
                        "max_abs_diff_to_first_form": diff,
                    }
                )
                print(
                    f"{form:20s} {kind:8s} B={batch:6d} D={dim}: {seconds * 1e6:10.1f} us  compile {compile_s:5.1f} s"
                    + ("" if diff is None else f"  |Δ| vs first {diff:.2e}"),
                    flush=True,
                )
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dim", type=int, default=27)
    parser.add_argument("--batches", default="640,10240")
    parser.add_argument("--forms", default=",".join(FORMS))
    parser.add_argument("--out", default=None, help="write the rows and device metadata as JSON here")
    args = parser.parse_args(argv)
    forms = args.forms.split(",")
    unknown = [f for f in forms if f not in FORMS]
    if unknown:
        parser.error(f"--forms: unknown {', '.join(unknown)}; allowed: {', '.join(FORMS)}")
    rows = measure(args.dim, [int(b) for b in args.batches.split(",")], forms)
    device = jax.devices()[0]
    print(f"\n{device.device_kind}, jax {jax.__version__}, D = {args.dim}")
    print("| form | program | B | µs per call | compile s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['form']} | {r['program']} | {r['batch']} | {r['us_per_call']:.0f} | {r['compile_s']:.1f} |")
    if args.out:
        meta = {
            "device": device.device_kind,
            "jax": jax.__version__,
            "date": time.strftime("%Y-%m-%dT%H%M%SZ", time.gmtime()),
        }
        with open(args.out, "w") as f:
            json.dump({**meta, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
