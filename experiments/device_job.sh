#!/usr/bin/env bash
# Run a job longer than one 10-minute device call: `start` launches it in its own process session
# (it survives the call's end while the machine stays warm), `wait` follows it for up to SECONDS and
# then packs JOBDIR/out into $OUT/job.tar.gz (also when the job is still running, so every call
# brings back what is finished so far). Chain `wait` calls within the machine's idle window.
# Usage (repository root, on the device machine):
#   bash experiments/device_job.sh start 'bash experiments/study_paper_gpu.sh /tmp/job/out'
#   bash experiments/device_job.sh wait 560
# The device machine gets a copy of the working tree, 64 MiB at most with the carried .whl/ (26 MB):
# since session 14 the committed raw results (experiments/results/, 55 MB) push it over, so move
# that folder aside for the call (mv experiments/results /tmp/r; ...; mv /tmp/r experiments/results).
set -u
job=/tmp/job
# The device returns files up to a size limit (a 14 MB job.tar.gz did not come back): files over
# 4 MB (the baselines study's traces.npz, say) stay out of the pack and are listed in it; fetch
# them with a separate call (cp them to $OUT) if needed.
pack() {
  (cd "$job" && find out -type f -size +4M > out/left_out.txt)
  tar czf "$1" -C "$job" --exclude-from="$job/out/left_out.txt" out
}
case ${1:?start|wait} in
  start)
    if [ -f "$job/pid" ] && [ ! -f "$job/rc" ] && kill -0 "$(cat "$job/pid")" 2>/dev/null; then
      echo "a job is still running (pid $(cat "$job/pid")); wait for it first"; exit 1
    fi
    rm -rf "$job" && mkdir -p "$job/out"
    setsid nohup bash -c "( $2 ); echo \$? > $job/rc" > "$job/log" 2>&1 < /dev/null &
    echo $! > "$job/pid"
    echo "started pid $!"
    shift 2
    if [ "${1:-}" = wait ]; then exec bash "$0" wait "${2:-560}"; fi
    ;;
  wait)
    t0=$(date +%s)
    n=0
    while [ ! -f "$job/rc" ] && [ $(( $(date +%s) - t0 )) -lt "${2:-560}" ]; do
      sleep 5; n=$((n + 1))
      if [ $((n % 4)) = 0 ]; then  # refresh what comes back, in case the call is cut off
        cp "$job/log" "$job/out/job.log" 2>/dev/null
        pack "${OUT:-/tmp}/job.tar.gz.tmp" && mv "${OUT:-/tmp}/job.tar.gz.tmp" "${OUT:-/tmp}/job.tar.gz"
      fi
    done
    [ -f "$job/rc" ] && echo "job finished rc=$(cat "$job/rc")" || echo "job still running"
    tr '\r' '\n' < "$job/log" | grep -v '/s\]$\|s/[a-z]*\]$' | tail -40
    tr "\r" "\n" < "$job/log" | tail -1
    cp "$job/log" "$job/out/job.log" 2>/dev/null
    pack "${OUT:-/tmp}/job.tar.gz"
    ;;
esac
