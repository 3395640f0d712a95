#!/usr/bin/env bash
# pause.sh pause|resume [why]: SIGSTOP / SIGCONT every process of the part's session (part.sh, the sweep
# and its workers, or extend.py and its runs), logged in pauses.csv, so that benchmarks and the full test
# suite get quiet cores.
set -u
log="${STUDY_CLONE:-/work/robustness-study}/runs/robustness/pauses.csv"
[ -f "$log" ] || echo "event,utc,why" > "$log"
sig=STOP; [ "$1" = resume ] && sig=CONT
for p in $(pgrep -f "robustness/part.sh|ramu sweep robustness"); do pkill -"$sig" -s "$(ps -o sid= -p "$p" | tr -d ' ')"; done
echo "$1,$(date -u +%FT%TZ),\"${2:-}\"" >> "$log"
