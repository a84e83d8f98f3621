#!/usr/bin/env bash
# Session 9's shortest device job (about 6 minutes, world-independent): A1 (10 000 GP-EI runs x 50
# steps, issue 12), D3 (the study's parts on the paper-size loop, cold/warm, issue 14), then D1 (the
# one-scan loop, cold/warm). Parts: experiments/gpu_parts.sh.
# Usage: bash experiments/device_job.sh start 'bash experiments/gpu_s9c.sh /tmp/job/out' wait 480
set -u
source "$(dirname "$0")/gpu_parts.sh" "${1:?output dir}"
part_a1 1
part_d3
part_d1
stamp "all done"
