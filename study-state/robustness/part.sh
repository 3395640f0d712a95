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
# The CPU as the main checkout's deep/hardware.py names it (model name, family, model: the guests show a
# bare "AMD EPYC" for every Zen); loaded by path, as it needs only the standard library.
cpu=$(python3 -c 'import importlib.util as u, sys; s = u.spec_from_file_location("hardware", sys.argv[1]); m = u.module_from_spec(s); s.loader.exec_module(m); print(m.cpu()[0])' "$here/../../deep/hardware.py")
commit=$(git rev-parse --short HEAD)
export STUDY_CPU="$cpu"  # extend.py's rows name the same CPU
start=$(date -u +%FT%TZ); t0=$(date +%s)
echo "start,$commit,$start,,,,\"$cpu\"" >> "$log"
.venv/bin/ramu sweep robustness --out "$out" --no-progress >> "$out/sweep.log" 2>&1
rc=$?
[ $rc -eq 0 ] && { .venv/bin/python "$here/extend.py" "$out" >> "$out/sweep.log" 2>&1; rc=$?; }
echo "end,$commit,$start,$(date -u +%FT%TZ),$(( $(date +%s) - t0 )),$rc,\"$cpu\"" >> "$log"
