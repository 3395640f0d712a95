#!/usr/bin/env bash
# pause.sh pause|resume [why]: SIGSTOP / SIGCONT every process of the part's session (part.sh, the sweep
# and its workers), logged in pauses.csv, so that benchmarks and the full test suite get quiet cores.
set -u
here=$(cd "$(dirname "$0")" && pwd)
study=$(basename "$here")
log="${STUDY_CLONE:-/work/study-$study}/runs/$study/pauses.csv"
[ -f "$log" ] || echo "event,utc,why" > "$log"
sig=STOP; [ "$1" = resume ] && sig=CONT
for p in $(pgrep -f "$study/part.sh|ramu sweep $study "); do pkill -"$sig" -s "$(ps -o sid= -p "$p" | tr -d ' ')"; done
echo "$1,$(date -u +%FT%TZ),\"${2:-}\"" >> "$log"
