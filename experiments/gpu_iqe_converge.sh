#!/usr/bin/env bash
# Tables I and II trained to convergence (issue 15, item 7) on one H100 in about 20 minutes:
# simulate the balanced 2290-image data set at 224x224 in memory (no OpenCV), then two
# `jaxus eval-iqe` runs on the same folds (same --seed, so the same stratified splits):
#   classifiers (ssop, bilinear): batch 64 with the linearly scaled rate (SGD 5e-3 x 64/16 = 2e-2),
#     2 warm-up epochs + cosine decay over at most 30 epochs;
#   U-Nets (djb, dc): batch 16, Adam 1e-3, 1 warm-up epoch + cosine over at most 30 epochs;
# both with a 10 % stratified validation split of each fold's training part, early stopping on the
# validation metric (accuracy | Dice; patience 6, not before epoch 10 / 8) and the best epoch's
# weights restored. Then the two results are merged into one folds.json + tables + val_curves.png.
# Usage on the device machine (after installing the wheel into /tmp/site, as gpu_iqe_cv.sh):
#   bash experiments/gpu_iqe_converge.sh "$OUT" [FOLDS=3] [BUDGET_S=1080]   (IQE_CLS_BATCH=32: other batch;
#   IQE_EPOCHS, IQE_PATIENCE, IQE_CLS_MIN_EPOCHS, IQE_UNET_MIN_EPOCHS: 30, 6, 10, 8 by default;
#   IQE_SKIP_UNETS=1: the classifiers only; IQE_SKIP_CLS=1: the U-Nets only; IQE_MONITOR=loss: stop on the validation loss;
#   IQE_BN_RECAL=K: the classifiers' BatchNorm statistics recomputed from K batches before each
#   validation and for the kept weights, `--bn-recalibrate K`)
# A CPU smoke of the same path at a tiny size (what experiments/results/cpu2_iqe_converge_smoke/
# holds): IQE_DATA=ds32.npz IQE_DTYPE=float32 PYTHON=.venv/bin/python IQE_MODEL_ARGS="--size 32
#   --stages 1,1 --width 8 --unet-width 8 --unet-depth 2" bash experiments/gpu_iqe_converge.sh OUT
#
# Measured (session 11, IQE_EPOCHS=20 IQE_PATIENCE=5, min epochs 8 / 6, 3 folds, H100 shared with the
# paper study): 368 s in all, classifiers 126 s, U-Nets 214 s (docs/iqe.md).
# The estimate made before that run: per-epoch times on an H100 from
# experiments/results/iqe_cv/folds.json (jax 0.11.2, bf16, batch 16, 2061 training images; a fold
# of 3 epochs plus its test prediction, folds 2-9): ssop 7.6-8.3 s, bilinear 6.2-8.2 s, djb/dc
# 5.3-5.4 s, i.e. <= 2.8 s / 2.7 s / 1.8 s per epoch; fold 1 (with compilation) 58.9 / 40.8 /
# 56.9 / 9.7 s, i.e. ~85 s (classifiers) and ~55 s (U-Nets) of compilation. Worst case, every run
# going the full 30 epochs on 90 % of the data and batch 64 no faster per image than batch 16
# (batch 16 is latency-bound, ~21 ms per step, so it should be faster):
#   classifiers 3 folds x (2.8 + 2.7) s x 0.9 x 30 = 446 s + ~100 s compile + validation
#     (206 images per epoch at >= 9 000 img/s: < 0.1 s)                    ~ 550 s (timeout 560)
#   U-Nets      3 folds x 2 x 1.8 s x 0.9 x 30   = 292 s + ~60 s compile + validation
#     (206 images per epoch at ~2 800 img/s fp32 throughput: ~0.07 s)     ~ 365 s
#   simulation 52 s (measured, docs/iqe.md) + two process starts           ~ 80 s
# about 1000 s in all; early stopping shortens it. Each eval-iqe rewrites its tables after every
# fold, so a run cut by its timeout still keeps its finished folds (report "k of FOLDS folds").
set -u
out=${1:?output dir}; folds=${2:-3}; budget=${3:-1080}
py=${PYTHON:-python}; data=${IQE_DATA:-/tmp/ds.npz}
read -r -a model_args <<< "${IQE_MODEL_ARGS:-}"
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
mkdir -p "$out"
log="$out/converge.log"
t0=$(date +%s)
if [[ -z "${IQE_DATA:-}" ]]; then
  timeout 170 $py experiments/simulate_npz.py --n 2290 --size 224 --out "$data" 2>&1 | grep -v warp | tee "$log"
fi
echo "simulate: $(( $(date +%s) - t0 )) s" | tee -a "$log"
common=(--data "$data" --folds "$folds" --dtype "${IQE_DTYPE:-bfloat16}" --val-fraction 0.1
        --monitor "${IQE_MONITOR:-metric}" --schedule cosine --epochs "${IQE_EPOCHS:-30}" --patience "${IQE_PATIENCE:-6}"
        --no-progress "${model_args[@]}")
if [[ "${IQE_SKIP_CLS:-0}" != 1 ]]; then
  timeout "${IQE_CLS_TIMEOUT:-560}" $py -m jaxus.cli eval-iqe "${common[@]}" --out "$out/classifiers" \
    --configs "${IQE_CLS_CONFIGS:-ssop,bilinear}" --batch-size "${IQE_CLS_BATCH:-64}" --lr-scale linear --warmup-epochs 2 --min-epochs "${IQE_CLS_MIN_EPOCHS:-10}" \
    --bn-recalibrate "${IQE_BN_RECAL:-0}" \
    2>&1 | grep -v warp | tee -a "$log"
  echo "classifiers done: $(( $(date +%s) - t0 )) s" | tee -a "$log"
fi
left=$(( budget - ($(date +%s) - t0) ))
(( left < 120 )) && left=120
if [[ "${IQE_SKIP_UNETS:-0}" != 1 ]]; then
  timeout "$left" $py -m jaxus.cli eval-iqe "${common[@]}" --out "$out/unets" \
    --configs "${IQE_UNET_CONFIGS:-djb,dc}" --batch-size 16 --warmup-epochs 1 --min-epochs "${IQE_UNET_MIN_EPOCHS:-8}" \
    2>&1 | grep -v warp | tee -a "$log"
  echo "unets done: $(( $(date +%s) - t0 )) s" | tee -a "$log"
fi
$py - "$out" <<'EOF' 2>&1 | tee -a "$log"
import json, sys
from pathlib import Path
from jaxus.iqe_flax import cv
out = Path(sys.argv[1])
parts = [json.loads(p.read_text()) for p in (out / "classifiers/folds.json", out / "unets/folds.json")
         if p.is_file()]
if parts:
    res = {"folds": {}, "seconds": {}, "training": {}, "parts": [p["config"] for p in parts],
           "config": parts[0]["config"], "machine": parts[0].get("machine"),
           "commands": [p.get("command") for p in parts], "wall_s": [p.get("wall_s") for p in parts]}
    for p in parts:
        for k in ("folds", "seconds", "training"):
            res[k].update(p[k])
    cv.write_tables(res, out / "merged")
    cv.plot_curves(res, out / "merged" / "val_curves.png")
    for name, t in res["training"].items():
        print(name, [(x["best_epoch"], x["epochs_run"], round(x["best_val_metric"], 4)) for x in t])
    for md in ("table1.md", "table2.md"):
        if (out / "merged" / md).is_file():
            print((out / "merged" / md).read_text())
EOF
echo "total: $(( $(date +%s) - t0 )) s" | tee -a "$log"
