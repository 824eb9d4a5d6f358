#!/usr/bin/env bash
# The device call behind ant_reference_v7: BI-PPO (MAR eta=0.3, sigma=1), Brax's PPO and
# our oracle `ppo` on Ant to 40M env steps each, in one call, each running alone on the GPU
# but for short overlaps: Brax compiles and runs while BI-PPO compiles (CPU), and the oracle
# starts once BI-PPO is done. Results land in $OUT/{bi,brax,ppo}; the log lines survive a cut.
set -u
export XLA_FLAGS=--xla_gpu_autotune_level=0
T0=$(date +%s)
run() {  # run DIR MEM_FRACTION TIMEOUT_S ARGS...
  local d=$1 f=$2 t=$3; shift 3
  mkdir -p "$OUT/$d"
  XLA_PYTHON_CLIENT_MEM_FRACTION=$f timeout "$t" python3 -u -m experiments.brax_reference \
    --steps 40000000 --eval-every 10 --brax-num-evals 12 --out "$OUT/$d" "$@" > "$OUT/$d/log.txt" 2>&1
  echo "$d rc $? at $(( $(date +%s) - T0 )) s" | tee -a "$OUT/timeline.txt"
}
nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT/card.txt"
date -u > "$OUT/timeline.txt"
run brax 0.3 240 --only brax &
run bi 0.6 400 --only bi
left=$(( 570 - ( $(date +%s) - T0 ) ))
run ppo 0.6 "$left" --only ppo
wait
for d in bi brax ppo; do echo "== $d"; tail -n 3 "$OUT/$d/log.txt"; done
cat "$OUT/timeline.txt"
