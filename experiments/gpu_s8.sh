#!/usr/bin/env bash
# Session 8's device job (issues 12, 14, 15), most decisive first, on the current world (session 8's
# in-plane wall contrast); every part writes under OUT as it finishes, so a job cut by the device
# budget keeps what ran:
#   A1 beside B (both on the GPU at once: their times are shared-GPU times):
#     A1. 10 000 GP-EI runs x 50 steps (bench_botorch.py --parts jaxus --sizes 10000), cold compile
#         apart from the run, with the quality reached;
#     B.  the paper study with the paper preset's converged IQE training (--runs 100);
#   then, the GPU alone:
#     D1. the paper-size closed loop (60 DK runs) cold then warm (exported program + XLA cache);
#     A2. the paper-size closed loop at 10 002 runs with its peak device memory, else 3 000, else
#         2 004;
#     D2. D1 cold with XLA's GPU autotuner off;
#     C.  Tables I/II to convergence, 3 folds (experiments/gpu_iqe_converge.sh), as far as it gets.
# Usage (repository root, device machine, after the install line of tools/device-wheels.sh):
#   bash experiments/device_job.sh start 'bash experiments/gpu_s8.sh /tmp/job/out' wait 560
set -u
out=${1:?output dir}
mkdir -p "$out"/{A,B,C,D}
export PYTHONPATH=${PYTHONPATH:-/tmp/site:$PWD} PYTHONUNBUFFERED=1
E=experiments
quiet() { tr '\r' '\n' | grep --line-buffered -v '/s\]$\|s/[a-z]*\]$\|warp'; }
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$out/timeline.txt"; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)"
  python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())"; } > "$out/machine.txt" 2>&1

stamp "A1/B start"
( export XLA_PYTHON_CLIENT_PREALLOCATE=false
  stamp "A1 start"
  timeout 300 python $E/bench_botorch.py --parts jaxus --steps 50 --sizes 10000 --repeats 1 \
    --out "$out/A/jaxus_10000.json" 2>&1 | quiet | tail -30 > "$out/A/jaxus_10000.log"
  stamp "A1 rc=${PIPESTATUS[0]}" ) &
gpei=$!
( export XLA_PYTHON_CLIENT_PREALLOCATE=false STUDY_DIR=/tmp/study
  study=/tmp/study
  run() { local name=$1; shift; mkdir -p "$out/B/$name"; local s=$SECONDS
    set -f
    python -m jaxus.cli study --out $study --no-png "$@" 2>&1 | quiet > "$out/B/$name/study.log"
    local rc=${PIPESTATUS[0]}; set +f
    echo "rc=$rc wall $(( SECONDS - s )) s" >> "$out/B/$name/study.log"
    cp $study/*.json $study/*.md $study/*.csv $study/*.png "$out/B/$name/" 2>/dev/null
    local bo; bo=$(python -c "import json; print(json.load(open('$study/stages.json'))['bo']['dir'])" 2>/dev/null) \
      && cp "$bo/timing.json" "$bo/traces.npz" "$out/B/$name/"
    stamp "B $name rc=$rc"; return "$rc"; }
  run paper --preset paper --runs 100 && {
    cp $study/dk-*/curves.npz "$out/B/" 2>/dev/null
    for q in qc qs; do cp $study/iqe-*/$q/meta.json "$out/B/iqe_${q}_meta.json" 2>/dev/null; done
    :; } ) &
study=$!
wait $gpei; wait $study
stamp "D start"
timeout 300 python $E/bench_closed_loop.py --runs 10 --kernel deep --repeats 2 --cold-warm \
  --out "$out/D/closed_loop_coldwarm.json" 2>&1 | quiet | tail -20 > "$out/D/coldwarm.log"
stamp "D1 rc=${PIPESTATUS[0]}"
stamp "A2 start"
for r in 1667 500 334; do
  timeout 420 python $E/bench_closed_loop.py --runs $r --kernel deep --repeats 1 --no-compile-cache \
    --out "$out/A/closed_loop_$((6 * r)).json" 2>&1 | quiet | tail -30 > "$out/A/closed_loop_$((6 * r)).log"
  rc=${PIPESTATUS[0]}
  stamp "A2 runs=$((6 * r)) rc=$rc"
  [ "$rc" = 0 ] && break
done

XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" timeout 200 python $E/bench_closed_loop.py \
  --runs 10 --kernel deep --repeats 2 --no-compile-cache --out "$out/D/closed_loop_autotune0.json" \
  2>&1 | quiet | tail -20 > "$out/D/autotune0.log"
stamp "D2 rc=${PIPESTATUS[0]}"
stamp "C start"
( export XLA_PYTHON_CLIENT_PREALLOCATE=false
  IQE_EPOCHS=20 IQE_PATIENCE=5 IQE_CLS_MIN_EPOCHS=8 IQE_UNET_MIN_EPOCHS=6 IQE_CLS_TIMEOUT=450 IQE_CLS_CONFIGS=ssop,bilinear IQE_UNET_CONFIGS=djb,dc \
    bash $E/gpu_iqe_converge.sh "$out/C" 3 720 > "$out/C/run.log" 2>&1
  stamp "C done" )
ls -la /tmp/study/*/ > "$out/tree.txt" 2>&1
stamp "all done"
