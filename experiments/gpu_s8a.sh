#!/usr/bin/env bash
# Session 8's short device job (~12 min): the world-independent measurements of issues 12 and 14,
# each alone on the GPU (the parts: experiments/gpu_parts.sh): A1 (twice timed), D1, D2, A2.
# gpu_s9.sh has most of these and the paper and baselines studies and Tables I/II.
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s8a.sh /tmp/job/out' wait 540
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
part_a1 2
part_d1
part_d2
part_a2
stamp "all done"
