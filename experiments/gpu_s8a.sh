#!/usr/bin/env bash
# Session 8's first device job: the world-independent measurements (issues 12 and 14), each alone
# on the GPU, writing under OUT as they finish (the paper study on the world waits for issue 15's
# renderer fix, experiments/gpu_s8b.sh):
#   A1. 10 000 GP-EI runs x 50 steps (bench_botorch.py --parts jaxus --sizes 10000), cold compile
#       apart from the run, with the quality reached (issue 12);
#   D1. the paper-size closed loop (60 DK runs) cold, then warm from the exported program + XLA
#       cache, each in a fresh process (issue 14); D2 cold with XLA's GPU autotuner off;
#   A2. the paper-size closed loop at 10 002 runs with its peak device memory, else 3 000, else 2 004.
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s8a.sh /tmp/job/out' wait 540
set -u
out=${1:?output dir}
mkdir -p "$out"/{A,D}
export PYTHONPATH=${PYTHONPATH:-/tmp/site:$PWD} PYTHONUNBUFFERED=1
E=experiments
quiet() { tr '\r' '\n' | grep --line-buffered -v '/s\]$\|s/[a-z]*\]$\|warp'; }
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$out/timeline.txt"; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)"
  python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())"; } > "$out/machine.txt" 2>&1
stamp "A1 start"
timeout 240 python $E/bench_botorch.py --parts jaxus --steps 50 --sizes 10000 --repeats 2 \
  --out "$out/A/jaxus_10000.json" 2>&1 | quiet | tail -30 > "$out/A/jaxus_10000.log"
stamp "A1 rc=${PIPESTATUS[0]}"
timeout 300 python $E/bench_closed_loop.py --runs 10 --kernel deep --repeats 2 --cold-warm \
  --out "$out/D/closed_loop_coldwarm.json" 2>&1 | quiet | tail -20 > "$out/D/coldwarm.log"
stamp "D1 rc=${PIPESTATUS[0]}"
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" timeout 200 python $E/bench_closed_loop.py \
  --runs 10 --kernel deep --repeats 2 --no-compile-cache --out "$out/D/closed_loop_autotune0.json" \
  2>&1 | quiet | tail -20 > "$out/D/autotune0.log"
stamp "D2 rc=${PIPESTATUS[0]}"
for r in 1667 500 334; do
  timeout 420 python $E/bench_closed_loop.py --runs $r --kernel deep --repeats 1 --no-compile-cache \
    --out "$out/A/closed_loop_$((6 * r)).json" 2>&1 | quiet | tail -30 > "$out/A/closed_loop_$((6 * r)).log"
  rc=${PIPESTATUS[0]}
  stamp "A2 runs=$((6 * r)) rc=$rc"
  [ "$rc" = 0 ] && break
done
stamp "all done"
