# Session 36 (327k_*: 2 seeds, 327,680 steps) and session 37 (819k_*: 4 seeds, 819,200 steps),
# both programs side by side on the 2-core developer CPU. From the repository root:
steps=${STEPS:-819200}; seeds=${SEEDS:-4}; out=${OUT:-/tmp/hme2}
mkdir -p $out
for mode in joint me1; do
  extra=""; [ $mode = me1 ] && extra="--set model_epochs=1"
  XLA_FLAGS=--xla_cpu_use_fusion_emitters=false PYTHONPATH=$PWD .venv/bin/python -m experiments.sweep \
    --tasks hopper --methods bi --etas 0.1,0.3 --sigmas 1 --no-clean --seeds $seeds --steps $steps \
    --episodes 10 --set share_first_layer=false $extra --out $out/$mode > $out/$mode.out 2>&1 &
done
wait
