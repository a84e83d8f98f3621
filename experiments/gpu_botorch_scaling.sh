#!/usr/bin/env bash
# One device call (issue 12, parts 1-2): jaxus beside BoTorch on the same BO problem, and the
# scaling curves of GP-EI and of the closed loop (quick preset). About 5 minutes on one H100.
# Every part writes its JSON under OUTDIR as soon as it finishes (a cut-off call keeps them).
#
# Cores (16): 0-3 the process holding the GPU (runs take turns through one lock file), 4-9 the
# cold compiles, 10-13 BoTorch on the CPU (4 threads), 14-15 the 2-core-CPU online latency
# (JAX_PLATFORMS=cpu, both libraries, 2 torch threads).
#
# Usage on the device machine, after the install line of tools/device-wheels.sh (mujoco-mjx is
# needed by the closed loop only):
#   bash experiments/gpu_botorch_scaling.sh "$OUT"
set -u
out=${1:?output dir}
mkdir -p "$out"
export PYTHONPATH=${PYTHONPATH:-/tmp/site:$PWD} PYTHONUNBUFFERED=1
export JAXUS_BENCH_LOCK=$out/.device.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
E=experiments
# sizes and cores (override for a dry run, e.g. experiments/gpu_botorch_scaling_tiny.env)
: "${STEPS:=50}" "${SIZES:=1 60 1000 10000}" "${GPEI_RUNS:=10 100}" "${GPEI_STEPS:=50 100 200}"
: "${GPEI_STEPS_RUNS:=1000}" "${LOOP_RUNS:=6 60 1002 10002}" "${LOOP_STEPS:=50 100}" "${LOOP_STEPS_RUNS:=60}"
: "${C_RUN:=0-3}" "${C_LOOP:=4-7}" "${C_GPEI:=8-9}" "${C_BOTORCH:=10-13}" "${C_CPU2:=14-15}"
: "${BOTORCH_THREADS:=4}" "${T:=1}"  # T scales every timeout (a dry run on a slow CPU: T=10)
t0=$(date +%s)
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)";
  python -c "import jax, torch, botorch; print('jax', jax.__version__, jax.devices()); print('torch', torch.__version__, torch.cuda.is_available(), 'botorch', botorch.__version__)"; } > "$out/machine.txt" 2>&1

# CPU side, in parallel with the GPU parts
JAX_PLATFORMS=cpu timeout $((330 * T)) taskset -c "$C_BOTORCH" python $E/bench_botorch.py --parts botorch \
  --steps "$STEPS" --botorch-devices cpu --botorch-runs 2 --botorch-threads "$BOTORCH_THREADS" \
  --max-seconds $((300 * T)) \
  --out "$out/botorch_cpu.json" > "$out/botorch_cpu.log" 2>&1 &
JAX_PLATFORMS=cpu timeout $((330 * T)) taskset -c "$C_CPU2" python $E/bench_botorch.py --parts online \
  --botorch-devices cpu --botorch-threads 2 --online-repeats "${ONLINE_REPEATS:-30}" --botorch-online-repeats "${BOTORCH_ONLINE_REPEATS:-3}" \
  --out "$out/cpu2_online.json" > "$out/cpu2_online.log" 2>&1 &

# GPU: the closed loop (2 compiles at a time) beside the GP-EI sizes
timeout $((280 * T)) python $E/bench_scaling.py --gpei-runs --gpei-steps --loop-runs $LOOP_RUNS \
  --loop-steps $LOOP_STEPS --loop-steps-runs "$LOOP_STEPS_RUNS" --jobs 2 --compile-cpus "$C_LOOP" \
  --run-cpus "$C_RUN" --max-seconds $((230 * T)) --out "$out/scaling_loop.json" > "$out/scaling_loop.log" 2>&1 &
loop=$!
{ timeout $((140 * T)) python $E/bench_botorch.py --parts jaxus --steps "$STEPS" --sizes $SIZES \
    --cpus "$C_RUN" --compile-cpus "$C_GPEI" --max-seconds $((120 * T)) --out "$out/jaxus_sizes.json"
  timeout $((120 * T)) python $E/bench_scaling.py --gpei-runs $GPEI_RUNS --gpei-steps $GPEI_STEPS \
    --gpei-steps-runs "$GPEI_STEPS_RUNS" --loop-runs --loop-steps --compile-cpus "$C_GPEI" \
    --run-cpus "$C_RUN" --max-seconds $((100 * T)) --out "$out/scaling_gpei.json"; } > "$out/gpei.log" 2>&1
wait $loop
echo "parallel phase done at $(( $(date +%s) - t0 )) s" >> "$out/gpei.log"

# GPU alone: BoTorch on CUDA (one run, cut at 60 s and extrapolated), then online on the GPU
timeout $((90 * T)) taskset -c "$C_RUN" python $E/bench_botorch.py --parts botorch --botorch-devices cuda \
  --steps "$STEPS" --botorch-runs 1 --max-seconds $((60 * T)) --out "$out/botorch_cuda.json" > "$out/botorch_cuda.log" 2>&1
timeout $((80 * T)) taskset -c "$C_RUN" python $E/bench_botorch.py --parts online --botorch-devices cuda \
  --online-repeats "${ONLINE_REPEATS:-30}" --botorch-online-repeats "${BOTORCH_ONLINE_REPEATS:-3}" --out "$out/gpu_online.json" > "$out/gpu_online.log" 2>&1
wait

python $E/bench_botorch.py --report "$out"/jaxus_sizes.json "$out"/botorch_cpu.json \
  "$out"/botorch_cuda.json "$out"/cpu2_online.json "$out"/gpu_online.json \
  --steps "$STEPS" --out "$out/bench_botorch.json" > "$out/table.md" 2>&1
python $E/plot_scaling.py "$out"/jaxus_sizes.json "$out"/scaling_gpei.json "$out"/scaling_loop.json \
  --out "$out" >> "$out/table.md" 2>&1
echo "total $(( $(date +%s) - t0 )) s" >> "$out/table.md"
cat "$out/table.md"
tail -n 4 "$out"/*.log
