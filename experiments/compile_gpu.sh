#!/usr/bin/env bash
# One device call for issue 14: the paper-size closed loop (60 DK runs), cold compile then warm
# start (two fresh processes, one new cache directory). For an old-vs-new ratio, run the same
# benchmark with --no-compile-cache from a checkout of the older commit in the same call.
# Usage on the device machine, from the repository root: bash experiments/compile_gpu.sh "$OUT"
set -u
out=${1:?output dir}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/machine.txt" 2>&1
python3 -c "import jax; print(jax.__version__, jax.devices())" >> "$out/machine.txt" 2>&1
quiet() { grep -v -i -E "warp|^\*+$|slow_operation|Very slow compile|^$"; }
timeout 180 python3 experiments/bench_closed_loop.py --runs 10 --kernel deep --repeats 2 \
  --cold-warm --out "$out/new_coldwarm.json" 2>&1 | quiet | tee "$out/new.log"
