#!/usr/bin/env bash
# The paper-size study on one GPU (issue 4): 224-px images, 2290-image dataset, RN50+SSoP and U-Net
# IQEs, 1200 DK poses, DK vs RBF × q_c vs q_s × P0/P1/P2, RUNS runs per cell (default 100).
# The GPU image has no OpenCV: the dataset stage keeps everything in DIR/dataset-*/dataset.npz and
# skips the PNG writer. Stages are cached: rerunning the same command resumes an interrupted study.
# Usage (repository root, on the device machine): bash experiments/study_paper_gpu.sh OUT [RUNS]
set -eu
out=${1:?output dir}
runs=${2:-100}
export PYTHONPATH=${PYTHONPATH:-}:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1 || true
( time python -m jaxus.cli study --preset paper --runs "$runs" --no-png --out "$out/study" ) \
  2>&1 | tr '\r' '\n' | grep -v 'it/s]$' | tee "$out/study.log"
cat "$out/study/stages.json"
