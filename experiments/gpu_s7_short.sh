#!/usr/bin/env bash
# What session 7's last ~7 device minutes could hold (after ~23 min of failed starts): the parts A1
# and D1 of gpu_s7.sh, each alone on the GPU, writing under OUT as they finish:
#   A1. 10 000 GP-EI runs x 50 steps (bench_botorch.py --parts jaxus --sizes 10000), cold compile
#       apart from the run, with the quality reached (issue 12);
#   D1. the paper-size closed loop (60 DK runs) cold, then warm from the exported program + XLA
#       cache, each in a fresh process (issue 14);
#   A2. if time is left, the paper-size closed loop at 3 000 runs with its peak device memory.
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s7_short.sh /tmp/job/out' wait 400
set -u
out=${1:?output dir}
mkdir -p "$out"
export PYTHONPATH=${PYTHONPATH:-/tmp/site:$PWD} PYTHONUNBUFFERED=1
E=experiments
quiet() { tr '\r' '\n' | grep --line-buffered -v '/s\]$\|s/[a-z]*\]$\|warp'; }
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$out/timeline.txt"; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)"
  python -c "import jax; print('jax', jax.__version__, jax.devices())"; } > "$out/machine.txt" 2>&1
timeout 200 python $E/bench_botorch.py --parts jaxus --steps 50 --sizes 10000 --repeats 2 \
  --out "$out/jaxus_10000.json" 2>&1 | quiet | tail -30 > "$out/jaxus_10000.log"
stamp "A1 rc=${PIPESTATUS[0]}"
timeout 300 python $E/bench_closed_loop.py --runs 10 --kernel deep --repeats 2 --cold-warm \
  --out "$out/closed_loop_coldwarm.json" 2>&1 | quiet | tail -20 > "$out/coldwarm.log"
stamp "D1 rc=${PIPESTATUS[0]}"
timeout 300 python $E/bench_closed_loop.py --runs 500 --kernel deep --repeats 1 --no-compile-cache \
  --out "$out/closed_loop_3000.json" 2>&1 | quiet | tail -30 > "$out/closed_loop_3000.log"
stamp "A2 rc=${PIPESTATUS[0]}"
