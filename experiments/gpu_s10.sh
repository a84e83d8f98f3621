#!/usr/bin/env bash
# Session 10's device job (issues 11, 12, 14, 15): gpu_s9.sh's parts (experiments/gpu_parts.sh) with
# the short, world-independent timings first, so that a job cut by the device budget keeps them:
#   1. each alone on the GPU: A1 (10 000 GP-EI runs), D3 (the study's parts cold/warm), D1 (the
#      one-scan closed loop cold/warm);
#   2. on the GPU at once (shared-GPU times, no preallocation): the paper study on the current world,
#      then the baselines study on its cached stages (B, E) | Tables I/II (C);
#   3. alone again: A2 (the largest closed loop that fits, with its peak memory), D2 (autotuner off).
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s10.sh /tmp/job/out' wait 530
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
part_a1 1
part_d3
part_d1
( export XLA_PYTHON_CLIENT_PREALLOCATE=false; part_b && part_e ) & be=$!
part_c & c=$!
wait $be; wait $c
part_a2
part_d2
stamp "all done"
