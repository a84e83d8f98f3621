#!/usr/bin/env bash
# Session 8's device job (issues 12, 14, 15), most decisive first, on the current world (session 8's
# in-plane wall contrast); every part (experiments/gpu_parts.sh) writes under OUT as it finishes,
# so a job cut by the device budget keeps what ran:
#   A1 beside B (both on the GPU at once: their times are shared-GPU times), then the GPU alone:
#   D1, A2, D2, then C as far as it gets.
# Usage (repository root, device machine, after the install line of tools/device-wheels.sh):
#   bash experiments/device_job.sh start 'bash experiments/gpu_s8.sh /tmp/job/out' wait 560
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
# A1 and B share the GPU: no preallocation (the later parts, alone, preallocate as usual)
( export XLA_PYTHON_CLIENT_PREALLOCATE=false; part_a1 1 ) & a1=$!
( export XLA_PYTHON_CLIENT_PREALLOCATE=false; part_b ) & b=$!
wait $a1; wait $b
part_d1
part_a2
part_d2
part_c
stamp "all done"
