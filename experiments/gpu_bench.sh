#!/usr/bin/env bash
# One device call measuring the BO core, the phantom and the IQEs: GPU figures, plus 2-core-CPU
# figures (JAX_PLATFORMS=cpu, each benchmark pinned to its own pair of cores with taskset) run in
# parallel on cores the GPU jobs do not use.
# Usage on the device machine (after installing .whl): bash experiments/gpu_bench.sh "$OUT"
set -u
final=${1:?output dir}
out=$(mktemp -d)  # many small files; they go back to $final as one tarball (the device returns <= 8 files)
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/machine.txt" 2>&1
lscpu | grep -E "Model name|^CPU\(s\)" >> "$out/machine.txt"
cpu2() {  # cores, timeout, log, command...
  local cores=$1 t=$2 log=$3; shift 3
  JAX_PLATFORMS=cpu timeout "$t" taskset -c "$cores" "$@" > "$out/$log" 2>&1
}
cpu2 0,1 560 cpu2_bo.log python experiments/bench_bo.py --runs 60 --repeats 1 --out "$out/cpu2_bo.json" &
cpu2 2,3 400 cpu2_phantom.log python experiments/bench_phantom.py --n 64 --repeats 5 --out "$out/cpu2_phantom.json" &
cpu2 4,5 300 cpu2_iqe.log python experiments/bench_iqe.py --models classifier-ssop,unet --dtypes float32 \
  --batch 8 --iters 3 --warmup 1 --out "$out/cpu2_iqe.json" &
g() { timeout "$1" taskset -c 6-15 "${@:2}"; }
g 200 python experiments/bench_bo.py --runs 60 1000 --out "$out/gpu_bo.json" 2>&1 | tee "$out/gpu_bo.log"
g 150 python experiments/bench_phantom.py --n 8192 --chunk 2048 --repeats 5 --out "$out/gpu_phantom.json" 2>&1 | tee "$out/gpu_phantom.log"
g 150 python experiments/bench_iqe.py --batch 256 --iters 20 --out "$out/gpu_iqe.json" 2>&1 | tee "$out/gpu_iqe.log"
wait
tail -n 5 "$out"/cpu2_*.log
tar -czf "$final/bench.tar.gz" -C "$out" .
