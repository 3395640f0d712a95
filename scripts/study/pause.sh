#!/usr/bin/env bash
# pause.sh STUDY pause|resume [why]: SIGSTOP / SIGCONT every process of STUDY's part (the sweep and its
# workers), logged in its pauses.csv, so that benchmarks and the full test suite get quiet cores.
. "$(dirname "$0")/common.sh"; shift
log="$clone/runs/$study/pauses.csv"
[ -f "$log" ] || echo "event,utc,why" > "$log"
sig=STOP; [ "$1" = resume ] && sig=CONT
for p in $(pgrep -f "ramu sweep $study "); do pkill -"$sig" -s "$(ps -o sid= -p "$p" | tr -d ' ')"; done
echo "$1,$(date -u +%FT%TZ),\"${2:-}\"" >> "$log"
