#!/usr/bin/env bash
# Session 10's device job (issues 11, 12, 14, 15): gpu_s9.sh's parts (experiments/gpu_parts.sh),
# ordered so that a job cut by the device budget keeps the most issues' figures:
#   1. each alone on the GPU (about 4 min): A1 (10 000 GP-EI runs, issue 12), D3 (the study's parts
#      cold/warm at paper size, issue 14);
#   2. on the GPU at once (shared-GPU times, no preallocation; about 13 min): the paper study on the
#      current world, then the baselines study on its cached stages (B, E; issues 15, 11) | Tables
#      I/II to convergence (C; issue 15);
#   3. alone again: A2 (the largest paper-size closed loop that fits, with its peak memory, issue
#      12), D1 (the one-scan closed loop cold/warm), D2 (autotuner off).
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s10.sh /tmp/job/out' wait 530
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
part_a1 1
part_d3
( export XLA_PYTHON_CLIENT_PREALLOCATE=false; part_b && part_e ) & be=$!
part_c & c=$!
wait $be; wait $c
part_a2
part_d1
part_d2
stamp "all done"
