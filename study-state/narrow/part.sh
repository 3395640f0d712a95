#!/usr/bin/env bash
# One part of the sweep of the study named by this folder: the same command every time, in the
# background of the caller. The sweep logs the part in parts.csv (commit, times, wall, outcome, CPU).
set -u
here=$(cd "$(dirname "$0")" && pwd)
study=$(basename "$here")
cd "${STUDY_CLONE:-/work/study-$study}"
out=runs/$study; mkdir -p "$out"
exec .venv/bin/ramu sweep "$study" --out "$out" --no-progress >> "$out/sweep.log" 2>&1
