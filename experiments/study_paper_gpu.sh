#!/usr/bin/env bash
# The paper-size study on one GPU (issue 4): 224-px images, 2290-image dataset, RN50+SSoP and U-Net
# IQEs, 1200 DK poses, DK vs RBF × q_c vs q_s × P0/P1/P2. First RUNS runs per cell (default 100),
# then, with every other stage cached, the paper's own 5 runs per cell (the "60-run study").
# The GPU image has no OpenCV: the dataset stage keeps everything in DIR/dataset-*/dataset.npz and
# skips the PNG writer. Stages are cached: rerunning the same command resumes an interrupted study.
# Each study's report (summary, figures, timings) is copied to OUT/r<RUNS>/.
# Usage (repository root, on the device machine): bash experiments/study_paper_gpu.sh OUT [RUNS]
# Extra overrides: STUDY_SET='--set iqe_epochs=30' bash experiments/study_paper_gpu.sh OUT 100
set -u
out=${1:?output dir}
runs=${2:-100}
study=${STUDY_DIR:-/tmp/study}
export PYTHONPATH=${PYTHONPATH:-}:$PWD PYTHONUNBUFFERED=1
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1 || true
for r in "$runs" 5; do
  mkdir -p "$out/r$r"
  t0=$SECONDS
  # shellcheck disable=SC2086  # STUDY_SET: extra --set KEY=VALUE overrides, word-split on purpose
  python -m jaxus.cli study --preset paper --runs "$r" --no-png --out "$study" ${STUDY_SET:-} 2>&1 \
    | tr '\r' '\n' | grep --line-buffered -v '/s\]$\|s/[a-z]*\]$' | tee "$out/r$r/study.log"
  echo "wall (incl. start-up and cached stages): $(( SECONDS - t0 )) s" \
    | tee -a "$out/r$r/study.log"
  cp "$study"/*.json "$study"/*.md "$study"/*.csv "$study"/*.png "$out/r$r/" 2>/dev/null
  for d in "$study"/bo-*; do
    [ "$(python -c "import json;print(json.load(open('$d/config.json'))['runs'])")" = "$r" ] \
      && cp "$d/timing.json" "$out/r$r/timing.json" && cp "$d/traces.npz" "$out/r$r/traces.npz"
  done
done
cp "$study"/dk-*/curves.npz "$study"/dkdata-*/dkdata.npz "$out/" 2>/dev/null
for q in qc qs; do cp "$study"/iqe-*/$q/meta.json "$out/iqe_${q}_meta.json" 2>/dev/null; done
ls -la "$study"/*/ > "$out/tree.txt"
