#!/usr/bin/env bash
# One part of the robustness sweep: the same command every time, in the background of the caller;
# a line in parts.csv when the part starts and another when it ends (a part killed with the session
# leaves only its start line; start.sh marks it killed). Once the sweep has finished every run, the
# plan's extension rule follows (extend.py; it does nothing where no run needs it), and the end line's
# exit is the last command's: the sweep's if it failed, else extend.py's.
set -u
here=$(cd "$(dirname "$0")" && pwd)
cd "${STUDY_CLONE:-/work/robustness-study}"
out=runs/robustness; mkdir -p "$out"
log="$out/parts.csv"
[ -f "$log" ] || echo "event,commit,start_utc,end_utc,wall_s,exit,cpu" > "$log"
# The CPU as main's deep.hardware.cpu() names it: the guests show a bare "AMD EPYC" for every Zen.
field() { grep -m1 "^$1\s*:" /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'; }
commit=$(git rev-parse --short HEAD); cpu="$(field 'model name') (family $(field 'cpu family'), model $(field model))"
export STUDY_CPU="$cpu"  # extend.py's rows name the same CPU
start=$(date -u +%FT%TZ); t0=$(date +%s)
echo "start,$commit,$start,,,,\"$cpu\"" >> "$log"
.venv/bin/ramu sweep robustness --out "$out" --no-progress >> "$out/sweep.log" 2>&1
rc=$?
[ $rc -eq 0 ] && { .venv/bin/python "$here/extend.py" "$out" >> "$out/sweep.log" 2>&1; rc=$?; }
echo "end,$commit,$start,$(date -u +%FT%TZ),$(( $(date +%s) - t0 )),$rc,\"$cpu\"" >> "$log"
