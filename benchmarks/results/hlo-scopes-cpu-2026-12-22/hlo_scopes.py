"""Optimized-HLO instructions of one of our programs, counted by the op_name JAX writes into them.

    PYTHONPATH=$PWD XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python hlo_scopes.py train_fn
    PYTHONPATH=$PWD XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python hlo_scopes.py finish 10

``train_fn``: BI's (``bi:model_epochs=1``) as ``benchmarks.compile_probe`` builds it (the gpu
preset, Ant, 4096 envs). ``finish N``: the sweep protocol's finish (the executions of the
best parameters; tiny Hopper BI, 2 runs) with N sampled episodes beside the 10 deterministic.
"""

import collections
import re
import sys
import time

import jax
import jax.numpy as jnp

# compile_probe's count (every ``name = ...`` line); the op is the word before the operands' "("
INSTRUCTION = re.compile(r"^\s*(ROOT\s+)?%?[\w.\-]+ = .*$", re.M)
OP = re.compile(r" = (?:\([^=]*\)|\S+) ([\w\-]+)\(")
OP_NAME = re.compile(r'op_name="([^"]*)"')
# name-stack entries that say how, not where: transformations and control flow
STRUCTURE = re.compile(r"(jit\(|while|body|cond|branch|vmap\(|checkpoint|remat|jvp\(|transpose\(|closed_call|pjit)")
# scopes of the algorithm's own ops (the filter's named scopes, the networks' modules)
NAMED = ("kalman_update", "refilter", "Transition", "ActorCritic", "env_step")
# a Flax layer's parameter initializer: its draws (and the fold-in of its rng) inside the layer's scope
INITIALIZERS = re.compile(
    r"(Dense|Head)[^/]*/(jit\(_orthogonal\)|jit\(_normal|jit\(_uniform|jit\(_threefry_fold_in\)|jit\(_truncated)"
)


def train_fn_lower():
    """A thunk that traces and lowers BI's train_fn (built outside the timed call)."""
    from benchmarks import measure
    from bippo_jax.train import make_train

    config = measure.trainer_config(measure.GPU_SIZES, "bi:model_epochs=1", "ant", 4096)
    train_fn = jax.jit(make_train(config))
    return lambda: train_fn.lower(jax.ShapeDtypeStruct((2,), jnp.uint32))


def finish_lower(sampled: int):
    """A thunk that traces and lowers the protocol's finish (its argument shapes found first)."""
    from bippo_jax.config import make_config
    from bippo_jax.evaluate import make_protocol
    from experiments import sweep

    config = make_config(sweep.program_overrides("tiny", "hopper", "bi", None, {}))
    protocol = make_protocol(config, 10, sampled_episodes=sampled)
    _, (keys, etas, sigmas) = sweep.grid_inputs(0, [(0.3, 1.0)], 2)
    init = jax.jit(jax.vmap(protocol.init))
    chunk = jax.jit(jax.vmap(protocol.chunk, in_axes=(0, 0, None)))
    carry = jax.eval_shape(init, keys, etas, sigmas)
    record = jax.eval_shape(chunk, carry, keys, jax.ShapeDtypeStruct((), jnp.int32))[1]
    records = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((x.shape[0], protocol.num_chunks) + x.shape[1:], x.dtype), record
    )
    finish = jax.jit(jax.vmap(protocol.finish))
    return lambda: finish.lower(carry, keys, records)


def main() -> None:
    what = sys.argv[1]
    lower = train_fn_lower() if what == "train_fn" else finish_lower(int(sys.argv[2]))
    start = time.perf_counter()
    lowered = lower()
    lowered_at = time.perf_counter()
    text = lowered.compile().as_text()
    compile_s = time.perf_counter() - lowered_at
    print(f"{' '.join(sys.argv[1:])}: lower {lowered_at - start:.1f} s, compile {compile_s:.1f} s")
    scopes, ops, kinds = collections.Counter(), collections.Counter(), collections.Counter()
    named = collections.Counter()  # instructions (initializers excluded) whose op_name holds each of NAMED
    total = 0
    for match in INSTRUCTION.finditer(text):
        total += 1
        op = OP.search(match.group(0))
        ops[op.group(1) if op else "?"] += 1
        name = OP_NAME.search(match.group(0))
        path = name.group(1) if name else ""
        scopes["/".join([p for p in path.split("/") if p and not STRUCTURE.match(p)][:2]) or "<no op_name>"] += 1
        for word in NAMED:
            if word in path and not INITIALIZERS.search(path):
                named[word] += 1
        if not name:
            kinds["no op_name (fusion parameters, tuple elements, copies)"] += 1
        elif "env_step" in path:
            kinds["MJX's step (env_step)"] += 1
        elif INITIALIZERS.search(path):
            kinds["the layers' parameter initializers (orthogonal: QR of normal draws; LeCun)"] += 1
        else:
            kinds["the rest"] += 1
    print(f"{total:,} instructions; erf_inv: {sum(v for k, v in scopes.items() if 'erf_inv' in k)}")
    for kind, count in kinds.most_common():
        print(f"| {kind} | {count:,} | {100 * count / total:.1f}% |")
    print("named (initializers excluded):", ", ".join(f"{w} {named[w]:,}" for w in NAMED))
    print("by op:", ", ".join(f"{k} {v}" for k, v in ops.most_common(12)))
    for scope, count in scopes.most_common(30):
        print(f"{count:6d} {scope}")


if __name__ == "__main__":
    main()
