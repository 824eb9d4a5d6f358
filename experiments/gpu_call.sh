#!/usr/bin/env bash
# One GPU job of the sweep at the paper layout: TASK's METHODS programs, SEEDS seeds,
# trained side by side on one GPU (each one's execution timed alone), paused after PAUSE
# seconds. Run the same command again on the same machine until the
# sweep reports nothing paused: the state in /tmp/sweep_state does not outlive the machine.
#   GIT_COMMIT=$(git rev-parse --short HEAD) TASK=hopper METHODS=bi,ei,ppo bash experiments/gpu_call.sh
# Needs brax, mujoco-mjx and distrax as wheels in .whl (benchmarks/README.md, "On the GPU"); writes into OUT_DIR (default /tmp/out).
# To carry paused programs to another machine: STATE_OUT=1 (the default; STATE_OUT=0 skips it)
# writes SWEEP_STATE into OUT_DIR after the job as <its folder's name>.tgz.part*, <= 15 MB each, and a manifest .tgz.sha256
# (sweep_state.tgz.part* by default; few files, as few come back). A machine can be taken back
# between calls, and what its /tmp held is then lost, so every job brings its state out. A call
# carries at most 64 MiB, so split it by program before carrying it (one archive each:
# tar czf hopper_bi.tgz sweep_state/hopper_bi), or carry its parts over several calls:
# STATE_IN=DIR gathers DIR's parts into /tmp/.state_in and unpacks, before the job, every group
# whose parts are all there and match their manifest (.tgz.sha256) into /tmp, keeping files
# already there (tar --skip-old-files), so a state newer than the carried one stays
# (experiments/state_carry.sh; a call carrying only some parts reports "waiting for").
# PREPARE_ONLY=1 installs the wheels, unpacks STATE_IN and starts MPS, then stops: a machine then
# holds more carried state than one call can carry beside the wheels, and jobs started side by
# side after it (each with its NAME and SWEEP_STATE) do not race to install.
# MPS=1 (the default; MPS=0 leaves it off) starts CUDA's Multi-Process Service daemon (if it is
# not running) so that the programs' kernels run on the device at the same time instead of
# taking turns: three of Hopper's programs side by side then train at ~1.15x the time of one
# alone, against the sum of their times without it (results/mps_h200_hopper).
# DETACH=1 starts the sweep in a process session of its own (setsid), which outlives the call
# while the machine is held, and returns after WAIT seconds (default 540) or when the sweep
# ends; the same command again, on the same machine, waits on that sweep instead of starting
# another. No program then pauses and compiles again each call: PAUSE is the whole grid's
# (default 1500 in this mode). Each call reports the chunks so far and brings the state out.
set -u
OUT_DIR=${OUT_DIR:-/tmp/out}
mkdir -p "$OUT_DIR"
WHEELS=${WHEELS:-.whl}  # a smaller folder of the same wheels leaves room for a carried state
if [ ! -f /tmp/site/.installed ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHEELS"/*.whl \
    && touch /tmp/site/.installed || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
export GIT_COMMIT=${GIT_COMMIT:-unknown}
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
PAUSE=${PAUSE:-490}
TASK=${TASK:-hopper}  # or several: TASK=hopper,walker2d
METHODS=${METHODS:-bi,ei,ppo,fa,bmi,dr,adr}
SEEDS=${SEEDS:-5}
LAYOUT=${LAYOUT:-paper}
SELECT=${SELECT:-evaluation}  # or training, update: selection by training returns (no evaluations; results/selection_rule_cpu_hopper)
NAME=${NAME:-${TASK//,/_}}  # the out folder /tmp/sweep_$NAME and archive sweep_$NAME.tar.gz
SWEEP_STATE=${SWEEP_STATE:-/tmp/sweep_state}  # another folder keeps a side experiment apart from the grid
# SWEEP_ARGS: more arguments for experiments.sweep, after the script's (a later --etas, --sigmas
# replaces the grid's), e.g. the mismatch runs:
#   SWEEP_ARGS="--etas 0.3 --sigmas 1 --no-clean --mechanism mcar --test burst:0.3:1,5,20,100 --test dead:0.1,0.3"
if [ -n "${STATE_IN:-}" ]; then  # parts accumulate in /tmp/.state_in over calls (experiments/state_carry.sh)
  bash experiments/state_carry.sh unpack "$STATE_IN" /tmp || exit 1
fi
if [ "${MPS:-1}" = 1 ]; then
  if pgrep -f nvidia-cuda-mps-control > /dev/null; then echo "MPS: running"
  elif command -v nvidia-cuda-mps-control > /dev/null && nvidia-cuda-mps-control -d; then
    # A client that cannot start under the daemon would fail every program: check one first.
    if python3 -c "import jax, jax.numpy as jnp; jnp.ones(2).sum().block_until_ready(); assert jax.default_backend() == 'gpu'"; then
      echo "MPS: started"
    else
      echo quit | nvidia-cuda-mps-control; echo "MPS: a JAX client failed under it; stopped, the programs take turns"
    fi
  else echo "MPS: nvidia-cuda-mps-control not found or failed to start; the programs take turns"; fi
fi 2>&1 | tee -a "$OUT_DIR/timeline.txt"
if [ "${PREPARE_ONLY:-0}" = 1 ]; then echo "installed, unpacked, MPS as above; no sweep"; exit 0; fi
T0=$(date +%s)
nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT_DIR/card.txt"
[ "${DETACH:-0}" = 1 ] && PAUSE=${PAUSE_DETACHED:-1500}
ARCHIVE=/tmp/sweep_$NAME.tar.gz LOG=/tmp/sweep_$NAME.log RC=/tmp/sweep_$NAME.rc
SWEEP=(python3 -u -m experiments.sweep --tasks "$TASK" --methods "$METHODS" --seeds "$SEEDS"
  --layout "$LAYOUT" --select-by "$SELECT" --exclusive-timing --state "$SWEEP_STATE" --pause-after "$PAUSE"
  --timeout $(( PAUSE + 50 )) --out /tmp/sweep_$NAME --archive "$ARCHIVE" ${SWEEP_ARGS:-})
if [ "${DETACH:-0}" != 1 ]; then
  rm -f "$RC"; timeout $(( PAUSE + 60 )) "${SWEEP[@]}" > "$LOG" 2>&1; echo $? > "$RC"
elif [ -f "$RC" ] || pgrep -f -- "--out /tmp/sweep_$NAME " > /dev/null; then
  echo "attached to the sweep $NAME started earlier" | tee -a "$OUT_DIR/timeline.txt"
else  # setsid: a process session of its own, which the end of this call does not kill
  setsid nohup bash -c "$(printf '%q ' timeout $(( PAUSE + 60 )) "${SWEEP[@]}") > $LOG 2>&1; echo \$? > $RC" \
    < /dev/null > /dev/null 2>&1 &
  echo "started the sweep $NAME detached" | tee -a "$OUT_DIR/timeline.txt"
fi
while [ ! -f "$RC" ] && [ $(( $(date +%s) - T0 )) -lt "${WAIT:-540}" ]; do sleep 5; done
[ -f "$RC" ] && cp "$ARCHIVE" "$OUT_DIR/" 2>/dev/null
cp "$LOG" "$OUT_DIR/sweep_$NAME.log"
echo "sweep rc $(cat "$RC" 2>/dev/null || echo running) at $(( $(date +%s) - T0 )) s" | tee -a "$OUT_DIR/timeline.txt"
du -sh "$SWEEP_STATE" | tee -a "$OUT_DIR/timeline.txt"
grep -h -E "^\[|compile" /tmp/sweep_$NAME/*.log | grep -v WARNING | tail -n 40
tail -n 15 "$LOG"
if [ "${STATE_OUT:-1}" = 1 ] && [ -d "$SWEEP_STATE" ]; then  # no state yet: no chunk ended
  # <its folder's name>.tgz.part* and .tgz.sha256: two jobs side by side keep apart
  bash experiments/state_carry.sh pack "$SWEEP_STATE" "$OUT_DIR" && ls -la "$OUT_DIR/$(basename "$SWEEP_STATE")".tgz.*
fi
