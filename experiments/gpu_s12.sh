#!/usr/bin/env bash
# The device job left after session 12 (issues 15 and 11), parts of experiments/gpu_parts.sh, all on
# one GPU at once (no preallocation), ≈ 20–28 min wall on an H100 (parts 1–2 ≈ 15–20, then 3):
#   1. the paper study with Table I's classifier recipe (B: ≤ 60 epochs, the validation loss with
#      patience 12, BatchNorm statistics recomputed; session 12's study predates it and its
#      classifier never output grade 5, so its q_c cells were void), then on its cached stages the
#      baselines study (E) and issue 11's ablations (F), so that both tables have q_c in the loop;
#   2. beside it: Table I's RN50+BP with the bilinear feature scaled to norm 8 (the default
#      bilinear_scale since session 13; C5, part_c3 with C3_CONFIGS=bilinear; session 12's BP, at
#      norm 1, still underfit at 60 epochs), then
#      Table II's U-Nets with a longer schedule (C4);
#   3. alone, last: the paper-size closed loop at 10 002 runs with the estimators (256 images) and the
#      simulator (256 poses per phantom) in blocks (A3, --score-batch 256 --scan-batch 256; 3 000 ran in
#      48.5 GB and 10 002 in one batch did not compile), ≤ 7 min; then G: the same seed twice, with and without
#      --deterministic (XLA's deterministic GPU ops), for the simulator and IQE training, ≈ 3 min.
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s12.sh /tmp/job/out' wait 530
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
export XLA_PYTHON_CLIENT_PREALLOCATE=false
( part_b && part_e && part_f ) & b=$!
# --bilinear-scale 8 spelt out: a stale install without the option fails instead of training s = 1
( C3_CONFIGS=bilinear C3_DIR=C5 IQE_MODEL_ARGS="--bilinear-scale 8" part_c3; part_c4 ) & c=$!
wait $b; wait $c
( unset XLA_PYTHON_CLIENT_PREALLOCATE; part_a3 1667 256 )  # last, alone, as part_a2 ran
part_g   # is a seeded GPU run bit-reproducible, with and without --deterministic? ≈ 3 min
stamp "all done"
