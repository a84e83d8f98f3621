#!/usr/bin/env bash
# Session 9's device job (issues 11, 12, 14, 15), built from experiments/gpu_parts.sh, every part
# writing under OUT as it finishes (a job cut by the device budget keeps what ran):
#   1. on the GPU at once (their times are shared-GPU times, no preallocation): the paper study on
#      the current world, then the baselines study on its cached stages (B, E) | Tables I/II (C);
#   2. then each alone on the GPU (timings and memory): A1 (10 000 GP-EI runs), D3 (the study's parts
#      cold/warm), D1 (the one-scan closed loop
#      cold/warm), A2 (the largest closed loop that fits), D2 (autotuner off).
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s9.sh /tmp/job/out' wait 540
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
( export XLA_PYTHON_CLIENT_PREALLOCATE=false; part_b && part_e ) & be=$!
part_c & c=$!
wait $be; wait $c
part_a1 1
part_d3
part_d1
part_a2
part_d2
stamp "all done"
