#!/usr/bin/env bash
# Session 25 (run 2026-12-17 on an H100 beside ant_reference_v11 PART=C; results in the shared-* folder): issue 5's compile target, compile only, so that it can share a device
# call with training runs (ant_reference_v11's PART=C). One compile_probe process per flag set
# compiles BI's train_fn (bi:model_epochs=1, Ant, 4096 envs) without running it, six at a time,
# beside one --parts probe (where the compile goes). Nothing here takes device time or more
# than a sliver of its memory; the compiles share the host's 16 cores with each other and with
# whatever else runs, so read compile s as ratios to the base set, not as an idle host's.
# Predictions: experiments/results/NOTES.md, session 25. Expects the wheels in /tmp/site.
set -u
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.05
F=$OUT/flags
mkdir -p "$F"
A=--xla_gpu_enable_llvm_module_compilation_parallelism=true
P="$A --xla_gpu_force_compilation_parallelism=8"
U=--xla_gpu_enable_while_loop_unrolling=WHILE_LOOP_UNROLLING_NO_UNROLL
L=--xla_llvm_disable_expensive_passes=true
T=JAX_THREEFRY_GPU_KERNEL_LOWERING=1  # an environment variable: compile_flags sets it, not XLA_FLAGS
G=--xla_gpu_enable_triton_gemm=false
(XLA_FLAGS=--xla_gpu_autotune_level=0 timeout "${PARTS_LIMIT:-300}" python3 -u -m benchmarks.compile_probe \
  --methods bi:model_epochs=1 --parts all --out "$F/parts.json" > "$F/parts.log" 2>&1) &
timeout "${FLAGS_LIMIT:-330}" python3 -u -m benchmarks.compile_flags --methods bi:model_epochs=1 --parts train_fn \
  --out "$F" --lanes 6 --timeout 300 --base=--xla_gpu_autotune_level=0 --set no_unroll="$U" --set parallel="$P" \
  --set threefry="$T" --set no_triton="$G" --set all5="$U $P $L $T $G" > "$F/flags.log" 2>&1
wait
# Does jaxlib 0.11.2 know the CPU flag the Makefile and tests set? (An unknown one aborts.)
XLA_FLAGS=--xla_cpu_use_fusion_emitters=false timeout 60 python3 -c "import jax; print('cpu flag ok', jax.numpy.ones(2).sum())" \
  > "$F/cpuflag.log" 2>&1
tail -n 1 "$F/cpuflag.log"
grep -v -i warn "$F/parts.log" | tail -n 8
tail -n 8 "$F/flags.log"
