#!/usr/bin/env bash
# Session 9's short device job, for a budget too small for gpu_s9.sh (about 10 minutes): the paper
# study on the current world alone on the GPU (B), then A1 (10 000 GP-EI runs) and D3 (the study's
# parts, cold/warm) as time allows. Parts: experiments/gpu_parts.sh.
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s9b.sh /tmp/job/out' wait 540
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
part_b
part_a1 1
part_d3
stamp "all done"
