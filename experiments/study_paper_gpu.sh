#!/usr/bin/env bash
# The paper-size study on one GPU (issue 4): 224-px images, 2290-image dataset, RN50+SSoP and U-Net
# IQEs, 1200 DK poses, DK vs RBF × q_c vs q_s × P0/P1/P2. First RUNS runs per cell (default 100),
# then, with every other stage cached, the paper's own 5 runs per cell (the "60-run study").
# The GPU image has no OpenCV: the dataset stage keeps everything in DIR/dataset-*/dataset.npz and
# skips the PNG writer. Stages are cached: rerunning the same command resumes an interrupted study.
# Each study's report (summary, figures, timings) is copied to OUT/r<RUNS>/.
# Usage (repository root, on the device machine): bash experiments/study_paper_gpu.sh OUT [RUNS]
# Extra overrides: STUDY_SET='--set iqe_epochs=30' bash experiments/study_paper_gpu.sh OUT 100
# (STUDY_SET is word-split: write JSON values without spaces, e.g. --set unet={"width":16}).
# Exits with the first failing study's status.
set -uo pipefail
status=0
out=${1:?output dir}
runs=${2:-100}
study=${STUDY_DIR:-/tmp/study}
export PYTHONPATH=${PYTHONPATH:-}:$PWD PYTHONUNBUFFERED=1
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1 || true
for r in "$runs" 5; do
  mkdir -p "$out/r$r"
  t0=$SECONDS
  set -f  # no globbing of STUDY_SET's JSON
  # shellcheck disable=SC2086  # STUDY_SET: extra --set KEY=VALUE overrides, word-split on purpose
  python -m jaxus.cli study --preset paper --runs "$r" --no-png --out "$study" ${STUDY_SET:-} 2>&1 \
    | tr '\r' '\n' | grep --line-buffered -v '/s\]$\|s/[a-z]*\]$' | tee "$out/r$r/study.log"
  rc=${PIPESTATUS[0]}
  set +f
  if [ "$rc" != 0 ]; then echo "study --runs $r failed: rc=$rc" | tee -a "$out/r$r/study.log"; status=$rc; break; fi
  echo "wall (incl. start-up and cached stages): $(( SECONDS - t0 )) s" \
    | tee -a "$out/r$r/study.log"
  cp "$study"/*.json "$study"/*.md "$study"/*.csv "$study"/*.png "$out/r$r/" 2>/dev/null
  bo=$(python -c "import json; print(json.load(open('$study/stages.json'))['bo']['dir'])")
  cp "$bo/timing.json" "$bo/traces.npz" "$out/r$r/"  # this study's BO stage (from stages.json)
done
cp "$study"/dk-*/curves.npz "$study"/dkdata-*/dkdata.npz "$out/" 2>/dev/null
for q in qc qs; do cp "$study"/iqe-*/$q/meta.json "$out/iqe_${q}_meta.json" 2>/dev/null; done
ls -la "$study"/*/ > "$out/tree.txt"
exit "$status"
