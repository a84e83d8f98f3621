#!/usr/bin/env bash
# One device call measuring the BO core and the IQEs: GPU figures, plus the 2-core-CPU figures on
# cores 0-1 of the same host (taskset, JAX_PLATFORMS=cpu) in parallel on separate cores.
# Usage on the device machine (after installing .whl): bash experiments/gpu_bench.sh "$OUT"
set -u
out=${1:?output dir}
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
lscpu | head -20 > "$out/cpu.txt"
( JAX_PLATFORMS=cpu timeout 540 taskset -c 0,1 python experiments/bench_bo.py --runs 60 --repeats 1 \
    --out "$out/bench_bo_cpu2.json" > "$out/bench_bo_cpu2.log" 2>&1
  JAX_PLATFORMS=cpu timeout 200 taskset -c 0,1 python experiments/bench_iqe.py --models classifier-ssop,unet \
    --dtypes float32 --batch 8 --iters 3 --warmup 1 --out "$out/bench_iqe_cpu2.json" > "$out/bench_iqe_cpu2.log" 2>&1 ) &
cpu=$!
timeout 300 taskset -c 2-15 python experiments/bench_bo.py --runs 60 1000 --out "$out/bench_bo_gpu.json" 2>&1 | tee "$out/bench_bo_gpu.log"
timeout 200 taskset -c 2-15 python experiments/bench_iqe.py --batch 256 --iters 20 --out "$out/bench_iqe_gpu.json" 2>&1 | tee "$out/bench_iqe_gpu.log"
wait $cpu
cat "$out"/bench_*_cpu2.log
