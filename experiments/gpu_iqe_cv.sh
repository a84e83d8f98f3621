#!/usr/bin/env bash
# Paper-size cross-validation of the IQEs on one GPU (Tables I and II): simulate the 2290-image
# data set at 224x224 in memory (no OpenCV), then `jaxus eval-iqe` with reduced epochs.
# Usage on the device machine (after installing .whl): bash experiments/gpu_iqe_cv.sh "$OUT" EPOCHS SECONDS
set -u
out=${1:?output dir}; epochs=${2:-3}; budget=${3:-400}
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
t0=$(date +%s)
timeout 170 python experiments/simulate_npz.py --n 2290 --size 224 --out /tmp/ds.npz 2>&1 | grep -v warp | tee "$out/cv.log"
echo "simulate: $(( $(date +%s) - t0 )) s" | tee -a "$out/cv.log"
timeout "$budget" python -m jaxus.cli eval-iqe --data /tmp/ds.npz --out "$out/iqe_cv" --folds 10 \
  --epochs "$epochs" --dtype bfloat16 --configs ssop,bilinear,djb,dc --no-progress 2>&1 | grep -v warp | tee -a "$out/cv.log"
echo "total: $(( $(date +%s) - t0 )) s" | tee -a "$out/cv.log"
