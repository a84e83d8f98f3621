#!/usr/bin/env bash
# The parts of the device jobs (gpu_s8a.sh, gpu_s9*.sh), sourced, not run: `source gpu_parts.sh OUT`
# makes OUT/{A,B,C,D}, writes OUT/machine.txt and defines one function per part, each writing its
# JSON and log under OUT and a line to OUT/timeline.txt as it finishes.
#   part_a1 [REPEATS]  10 000 GP-EI runs x 50 steps (bench_botorch.py --parts jaxus --sizes 10000),
#                      cold compile apart from the run, with the quality reached (issue 12)
#   part_a2            the paper-size closed loop at 10 002 runs with its peak device memory, else
#                      3 000, else 2 004 (issue 12)
#   part_a3 [R] [B]    part_a2 at 6 x R runs (default 10 002), estimators and simulator in blocks
#                      of B (--score-batch B --scan-batch B, default 256)
#   part_g             determinism: simulate 300 images and a 2-fold, 3-epoch eval-iqe twice each,
#                      with and without XLA's deterministic GPU ops (`--deterministic`)
#   part_b             the paper study, --preset paper --runs 100 (issue 15)
#   part_c             Tables I/II to convergence, 3 folds (gpu_iqe_converge.sh; issue 15)
#   part_d1            the paper-size closed loop (60 DK runs) cold, then warm from the exported
#                      program + XLA cache, each in a fresh process (issue 14)
#   part_d2            part_d1's cold compile with XLA's GPU autotuner off (issue 14)
#   part_d3            part_d1 as `jaxus study` runs it: the shared evaluate program + the method's
#                      four parts, compiled on 4 threads beside each other, cold then warm (issue 14)
#   part_e             the baselines study on part_b's cached stages, --preset baselines --runs 100
#                      (issue 11; run after part_b, in the same study directory)
#   part_f             the ablations of issue 11 (experiments/ablations.sh) on part_b's cached
#                      stages (run after part_b)
#   (RN50+BP in part_c, part_c2 and part_c3 is at the code's bilinear_scale: 1 up to session 12's
#   runs, 8 since session 13; IQE_MODEL_ARGS="--bilinear-scale 1" gives the earlier model)
#   part_c2            Table I only, longer: classifiers ≤ 60 epochs, early stopping on the
#                      validation loss, patience 12, not before epoch 20 (session 11's part_c
#                      stopped them early on a noisy accuracy curve; issue 15)
#   part_c3            part_c2 for RN50+SSoP with the BatchNorm statistics recalibrated from 16
#                      batches before each validation (--bn-recalibrate 16; session 12 found the
#                      running averages lagging the weights), the paper preset's classifier recipe;
#                      C3_CONFIGS=bilinear for RN50+BP, C3_DIR=NAME for another output folder
#   part_c4            Table II only, longer: U-Nets ≤ 40 epochs, patience 8, not before epoch 10
#                      (session 11's L_DC hit its 20-epoch cap still improving; issue 15)
#   part_c6 [CONFIGS]  part_c4 monitoring the validation loss (default L_DJB only; `part_c6 dc`
#                      is the L_DC run session 14 could not fit)
out=${1:?output dir}
mkdir -p "$out"/{A,B,C,C2,D}
export PYTHONPATH=${PYTHONPATH:-/tmp/site:$PWD} PYTHONUNBUFFERED=1
E=experiments
source "$E/ablations.sh"
quiet() { tr '\r' '\n' | grep --line-buffered -v '/s\]$\|s/[a-z]*\]$\|warp'; }
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$out/timeline.txt"; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)"
  python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())"; } > "$out/machine.txt" 2>&1

part_a1() {
  stamp "A1 start"
  timeout 300 python $E/bench_botorch.py --parts jaxus --steps 50 --sizes 10000 --repeats "${1:-1}" \
    --out "$out/A/jaxus_10000.json" 2>&1 | quiet | tail -30 > "$out/A/jaxus_10000.log"
  stamp "A1 rc=${PIPESTATUS[0]}"
}

part_a2() {
  local r rc
  for r in 1667 500 334; do
    timeout 420 python $E/bench_closed_loop.py --runs $r --kernel deep --repeats 1 --no-compile-cache \
      --out "$out/A/closed_loop_$((6 * r)).json" 2>&1 | quiet | tail -30 > "$out/A/closed_loop_$((6 * r)).log"
    rc=${PIPESTATUS[0]}
    stamp "A2 runs=$((6 * r)) rc=$rc"
    [ "$rc" = 0 ] && break
  done
}

part_a3() {  # [RUNS_PER_CELL=1667] [BLOCK=256]: part_a2 with the estimators and the simulator in
  # blocks of BLOCK (--score-batch, --scan-batch; session 12's 10 002 runs in one batch did not compile)
  local r=${1:-1667} sb=${2:-256}
  timeout 420 python $E/bench_closed_loop.py --runs "$r" --kernel deep --repeats 1 --no-compile-cache \
    --score-batch "$sb" --scan-batch "$sb" --out "$out/A/closed_loop_$((6 * r))_blocks$sb.json" 2>&1 \
    | quiet | tail -30 > "$out/A/closed_loop_$((6 * r))_blocks$sb.log"
  stamp "A3 runs=$((6 * r)) blocks=$sb rc=${PIPESTATUS[0]}"
}

part_g() {  # is a seeded run bit-reproducible on the GPU, with and without --deterministic?
  # (G_N, G_SIZE, G_DTYPE, G_MODEL_ARGS: a smaller smoke of the same path on the CPU)
  local d="$out/G" tag mode n=${G_N:-300} size=${G_SIZE:-224}
  mkdir -p "$d"
  stamp "G start"
  for tag in a b; do
    timeout 150 python $E/simulate_npz.py --n "$n" --size "$size" --out "/tmp/g_plain_$tag.npz" 2>&1 | tail -1
    XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_deterministic_ops=true" timeout 150 python $E/simulate_npz.py \
      --n "$n" --size "$size" --out "/tmp/g_det_$tag.npz" 2>&1 | tail -1
    for mode in plain det; do
      # shellcheck disable=SC2046,SC2086
      timeout 200 python -m jaxus.cli eval-iqe --data /tmp/g_det_a.npz --folds 2 --epochs 3 \
        --configs ssop --dtype "${G_DTYPE:-bfloat16}" --batch-size 64 --lr-scale linear \
        --val-fraction 0.1 --bn-recalibrate 4 --no-progress --no-compile-cache --fresh \
        --out "$d/${mode}_$tag" \
        ${G_MODEL_ARGS:-} $([ $mode = det ] && echo --deterministic) 2>&1 | quiet | tail -3
    done
  done > "$d/run.log" 2>&1
  python - "$d" >> "$d/run.log" 2>&1 <<'PY'
import json, sys
import numpy as np
d = sys.argv[1]
res = {}
for mode in ("plain", "det"):  # each comparison on its own: a missing or cut run loses only itself
    try:
        a, b = (np.load(f"/tmp/g_{mode}_{t}.npz") for t in "ab")
        res[f"simulate_{mode}_identical"] = all(np.array_equal(a[k], b[k]) for k in a.files)
    except Exception as e:
        res[f"simulate_{mode}_identical"] = f"not compared: {e!r}"
    try:
        fa, fb = (json.load(open(f"{d}/{mode}_{t}/folds.json")) for t in "ab")
        la, lb = (np.array([x["loss"] for x in f["training"]["ssop"]]) for f in (fa, fb))
        if la.shape != lb.shape:
            raise ValueError(f"loss curves of shapes {la.shape} and {lb.shape}")
        res[f"eval_iqe_{mode}_identical"] = fa["folds"] == fb["folds"] and np.array_equal(la, lb)
        res[f"eval_iqe_{mode}_max_loss_diff"] = float(np.max(np.abs(la - lb)))
    except Exception as e:
        res[f"eval_iqe_{mode}_identical"] = f"not compared: {e!r}"
json.dump(res, open(f"{d}/determinism.json", "w"), indent=1)
print(res)
PY
  stamp "G done"
}

study_into() {  # NAME ARGS...: one `jaxus study` into /tmp/study, its outputs copied to OUT/B/NAME
  local study=/tmp/study name=$1 s=$SECONDS rc bo; shift
  mkdir -p "$out/B/$name"
  python -m jaxus.cli study --out $study --no-png "$@" 2>&1 | quiet > "$out/B/$name/study.log"
  rc=${PIPESTATUS[0]}
  echo "rc=$rc wall $(( SECONDS - s )) s" >> "$out/B/$name/study.log"
  cp $study/*.json $study/*.md $study/*.csv $study/*.png "$out/B/$name/" 2>/dev/null
  bo=$(python -c "import json; print(json.load(open('$study/stages.json'))['bo']['dir'])" 2>/dev/null) \
    && cp "$bo/timing.json" "$bo/traces.npz" "$out/B/$name/"
  if [ "$rc" = 0 ]; then
    cp $study/dk-*/curves.npz "$out/B/" 2>/dev/null
    for q in qc qs; do cp $study/iqe-*/$q/meta.json "$out/B/iqe_${q}_meta.json" 2>/dev/null; done
  fi
  ls -la $study/*/ > "$out/B/tree.txt" 2>&1
  stamp "B $name rc=$rc"
  return "$rc"
}

part_b() { study_into paper --preset paper --runs 100; }

part_e() { study_into baselines --preset baselines --runs 100; }

part_f() { ablations study_into; }

part_c2() {
  stamp "C2 start"
  XLA_PYTHON_CLIENT_PREALLOCATE=false IQE_EPOCHS=60 IQE_PATIENCE=12 IQE_CLS_MIN_EPOCHS=20 IQE_MONITOR=loss \
    IQE_CLS_TIMEOUT=600 IQE_SKIP_UNETS=1 IQE_CLS_CONFIGS=ssop,bilinear \
    bash $E/gpu_iqe_converge.sh "$out/C2" 3 720 > "$out/C2/run.log" 2>&1
  stamp "C2 rc=$?"
}

part_c3() {
  local d="${C3_DIR:-C3}"
  stamp "$d start"
  mkdir -p "$out/$d"
  XLA_PYTHON_CLIENT_PREALLOCATE=false IQE_EPOCHS=60 IQE_PATIENCE=12 IQE_CLS_MIN_EPOCHS=20 IQE_MONITOR=loss \
    IQE_BN_RECAL=16 IQE_CLS_TIMEOUT="${C3_TIMEOUT:-600}" IQE_SKIP_UNETS=1 IQE_CLS_CONFIGS="${C3_CONFIGS:-ssop}" \
    bash $E/gpu_iqe_converge.sh "$out/$d" 3 720 > "$out/$d/run.log" 2>&1
  stamp "$d rc=$?"
}

part_c4() {
  stamp "C4 start"
  mkdir -p "$out/C4"
  XLA_PYTHON_CLIENT_PREALLOCATE=false IQE_EPOCHS=40 IQE_PATIENCE=8 IQE_UNET_MIN_EPOCHS=10 \
    IQE_SKIP_CLS=1 IQE_UNET_CONFIGS=djb,dc bash $E/gpu_iqe_converge.sh "$out/C4" 3 "${C4_BUDGET:-600}" \
    > "$out/C4/run.log" 2>&1
  stamp "C4 rc=$?"
}

part_c6() {  # [CONFIGS=djb]: part_c4 monitoring the validation loss (session 14 ran L_DJB, 286 s:
  # C4's Dice monitor stopped two folds of each loss at epochs 10-12 on an early peak)
  stamp "C6 start"
  mkdir -p "$out/C6"
  XLA_PYTHON_CLIENT_PREALLOCATE=false IQE_EPOCHS=40 IQE_PATIENCE=8 IQE_UNET_MIN_EPOCHS=10 IQE_MONITOR=loss \
    IQE_SKIP_CLS=1 IQE_UNET_CONFIGS="${1:-djb}" bash $E/gpu_iqe_converge.sh "$out/C6" 3 "${C6_BUDGET:-600}" \
    > "$out/C6/run.log" 2>&1
  stamp "C6 rc=$?"
}

part_c() {
  stamp "C start"
  XLA_PYTHON_CLIENT_PREALLOCATE=false IQE_EPOCHS=20 IQE_PATIENCE=5 IQE_CLS_MIN_EPOCHS=8 IQE_UNET_MIN_EPOCHS=6 IQE_CLS_TIMEOUT=450 \
    IQE_CLS_CONFIGS=ssop,bilinear IQE_UNET_CONFIGS=djb,dc \
    bash $E/gpu_iqe_converge.sh "$out/C" 3 720 > "$out/C/run.log" 2>&1
  stamp "C rc=$?"
}

part_d1() {
  timeout 300 python $E/bench_closed_loop.py --runs 10 --kernel deep --repeats 2 --cold-warm \
    --out "$out/D/closed_loop_coldwarm.json" 2>&1 | quiet | tail -20 > "$out/D/coldwarm.log"
  stamp "D1 rc=${PIPESTATUS[0]}"
}

part_d3() {
  timeout 300 python $E/bench_closed_loop.py --runs 10 --kernel deep --repeats 2 --cold-warm \
    --parts --compile-threads 4 --out "$out/D/closed_loop_parts_coldwarm.json" 2>&1 | quiet \
    | tail -20 > "$out/D/parts_coldwarm.log"
  stamp "D3 rc=${PIPESTATUS[0]}"
}

part_d2() {
  XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" timeout 200 python $E/bench_closed_loop.py \
    --runs 10 --kernel deep --repeats 2 --no-compile-cache --out "$out/D/closed_loop_autotune0.json" \
    2>&1 | quiet | tail -20 > "$out/D/autotune0.log"
  stamp "D2 rc=${PIPESTATUS[0]}"
}
