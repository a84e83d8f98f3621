#!/usr/bin/env bash
# One device call (issue 12, parts 1-2): jaxus beside BoTorch on the same BO problem, and the
# scaling curves of GP-EI and of the closed loop (quick preset). Expected 5-6 minutes on one
# H100 (not yet measured there); the timeouts bound it to 6 minutes (345 s).
# Every part writes its JSON as soon as it finishes, in a work directory packed every 20 s into
# OUTDIR/botorch_scaling.tar.gz (the device returns at most 8 files; a cut-off call keeps the
# last pack); at the end OUTDIR also gets table.md, bench_botorch.json and the PNGs.
#
# Cores (16): 0-3 the process holding the GPU (runs take turns through one lock file), 4-9 the
# cold compiles, 10-13 BoTorch on the CPU (4 runs side by side, one process of 1 thread per core),
# 14-15 the 2-core-CPU online latency (JAX_PLATFORMS=cpu, both libraries, 2 torch threads).
#
# Usage on the device machine, after the install line of tools/device-wheels.sh (mujoco-mjx is
# needed by the closed loop only):
#   bash experiments/gpu_botorch_scaling.sh "$OUT"
set -u
final=${1:?output dir}
mkdir -p "$final"
out=$(mktemp -d)
pack() { tar czf "$final/botorch_scaling.tar.gz.tmp" -C "$out" . && mv "$final/botorch_scaling.tar.gz.tmp" "$final/botorch_scaling.tar.gz"; }
( while sleep 20; do pack; done ) &
packer=$!
export PYTHONPATH=${PYTHONPATH:-/tmp/site:$PWD} PYTHONUNBUFFERED=1
export JAXUS_BENCH_LOCK=$out/device.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
E=experiments
# sizes and cores; a dry run on a 2-core CPU (what was tested, ~25 min under load):
#   STEPS=3 SIZES="1 2" GPEI_RUNS=3 GPEI_STEPS="3 4" GPEI_STEPS_RUNS=2 LOOP_RUNS=6 LOOP_STEPS="2 3" \
#   LOOP_STEPS_RUNS=6 C_RUN=0-1 C_LOOP=0-1 C_GPEI=0-1 C_BOTORCH=0-1 C_CPU2=0-1 BOTORCH_PROCS=2 T=10 \
#   ONLINE_REPEATS=5 BOTORCH_ONLINE_REPEATS=1 bash experiments/gpu_botorch_scaling.sh /tmp/dry
: "${STEPS:=50}" "${SIZES:=1 60 1000 10000}" "${GPEI_RUNS:=100}" "${GPEI_STEPS:=50 100 200}"
: "${GPEI_STEPS_RUNS:=1000}" "${LOOP_RUNS:=6 60 1002 10002}" "${LOOP_STEPS:=50 100}" "${LOOP_STEPS_RUNS:=60}"
: "${C_RUN:=0-3}" "${C_LOOP:=4-7}" "${C_GPEI:=8-9}" "${C_BOTORCH:=10-13}" "${C_CPU2:=14-15}"
: "${BOTORCH_PROCS:=4}" "${T:=1}"  # T scales every timeout (a dry run on a slow CPU: T=10)
t0=$(date +%s)
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)";
  python -c "import jax, torch, botorch; print('jax', jax.__version__, jax.devices()); print('torch', torch.__version__, torch.cuda.is_available(), 'botorch', botorch.__version__)"; } > "$out/machine.txt" 2>&1

# CPU side, in parallel with the GPU parts
cpu_jobs=()
for i in $(seq 0 $((BOTORCH_PROCS - 1))); do  # one BoTorch run per process and core, in parallel
  core=$(( ${C_BOTORCH%-*} + i % (${C_BOTORCH#*-} - ${C_BOTORCH%-*} + 1) ))
  JAX_PLATFORMS=cpu timeout $((300 * T)) taskset -c $core python $E/bench_botorch.py --parts botorch \
    --steps "$STEPS" --botorch-devices cpu --botorch-first "$i" --botorch-runs 1 --botorch-threads 1 \
    --max-seconds $((270 * T)) --out "$out/botorch_cpu_$i.json" > "$out/botorch_cpu_$i.log" 2>&1 &
  cpu_jobs+=($!)
done
JAX_PLATFORMS=cpu timeout $((300 * T)) taskset -c "$C_CPU2" python $E/bench_botorch.py --parts online --online-configs default fast \
  --botorch-devices cpu --botorch-threads 2 --online-repeats "${ONLINE_REPEATS:-30}" --botorch-online-repeats "${BOTORCH_ONLINE_REPEATS:-3}" \
  --out "$out/cpu2_online.json" > "$out/cpu2_online.log" 2>&1 &
cpu_jobs+=($!)

# GPU: the closed loop (2 compiles at a time) beside the GP-EI sizes
timeout $((230 * T)) python $E/bench_scaling.py --gpei-runs --gpei-steps --loop-runs $LOOP_RUNS \
  --loop-steps $LOOP_STEPS --loop-steps-runs "$LOOP_STEPS_RUNS" --jobs 2 --compile-cpus "$C_LOOP" \
  --run-cpus "$C_RUN" --max-seconds $((180 * T)) --out "$out/scaling_loop.json" > "$out/scaling_loop.log" 2>&1 &
loop=$!
{ timeout $((110 * T)) python $E/bench_botorch.py --parts jaxus --steps "$STEPS" --sizes $SIZES \
    --cpus "$C_RUN" --compile-cpus "$C_GPEI" --max-seconds $((85 * T)) --out "$out/jaxus_sizes.json"
  timeout $((35 * T)) python $E/bench_scaling.py --gpei-runs "$GPEI_STEPS_RUNS" --gpei-steps "$STEPS" \
    --gpei-config fast --loop-runs --loop-steps --compile-cpus "$C_GPEI" --run-cpus "$C_RUN" \
    --out "$out/scaling_gpei_fast.json"
  timeout $((85 * T)) python $E/bench_scaling.py --gpei-runs $GPEI_RUNS --gpei-steps $GPEI_STEPS \
    --gpei-steps-runs "$GPEI_STEPS_RUNS" --loop-runs --loop-steps --compile-cpus "$C_GPEI" \
    --run-cpus "$C_RUN" --max-seconds $((55 * T)) --out "$out/scaling_gpei.json"; } > "$out/gpei.log" 2>&1
wait $loop
echo "parallel phase done at $(( $(date +%s) - t0 )) s" >> "$out/gpei.log"

# GPU alone: BoTorch on CUDA (one run, cut at 30 s and extrapolated), then online on the GPU
timeout $((50 * T)) taskset -c "$C_RUN" python $E/bench_botorch.py --parts botorch --botorch-devices cuda \
  --steps "$STEPS" --botorch-runs 1 --max-seconds $((30 * T)) --out "$out/botorch_cuda.json" > "$out/botorch_cuda.log" 2>&1
timeout $((50 * T)) taskset -c "$C_RUN" python $E/bench_botorch.py --parts online --online-configs default fast --botorch-devices cuda \
  --online-repeats "${ONLINE_REPEATS:-30}" --botorch-online-repeats "${BOTORCH_ONLINE_REPEATS:-2}" --out "$out/gpu_online.json" > "$out/gpu_online.log" 2>&1
wait "${cpu_jobs[@]}"

python $E/bench_botorch.py --report "$out"/jaxus_sizes.json "$out"/botorch_cpu_*.json \
  "$out"/botorch_cuda.json "$out"/cpu2_online.json "$out"/gpu_online.json \
  --steps "$STEPS" --out "$out/bench_botorch.json" > "$out/table.md" 2>&1
python $E/plot_scaling.py "$out"/jaxus_sizes.json "$out"/scaling_gpei.json "$out"/scaling_loop.json \
  --out "$out" >> "$out/table.md" 2>&1
echo "total $(( $(date +%s) - t0 )) s" >> "$out/table.md"
kill $packer 2>/dev/null
pack
cp "$out"/table.md "$out"/bench_botorch.json "$out"/*.png "$final"/ 2>/dev/null
cat "$out/table.md"
tail -n 4 "$out"/*.log
