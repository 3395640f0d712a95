#!/usr/bin/env bash
# stop.sh STUDY [why]: kill the part's whole session (the sweep and every worker it started), logged in
# pauses.csv. Killing only the sweep's process can leave a worker of an older pinned commit training
# on, holding its run's lock, so that the next part fails that run. The next start.sh resumes from the
# runs' last checkpoints.
. "$(dirname "$0")/common.sh"; shift
log="$clone/runs/$study/pauses.csv"
for p in $(pgrep -f "ramu sweep $study "); do pkill -KILL -s "$(ps -o sid= -p "$p" | tr -d ' ')"; done
echo "stop,$(date -u +%FT%TZ),\"${1:-}\"" >> "$log"
