#!/usr/bin/env bash
# part.sh STUDY: one part of STUDY's sweep, the same command every time, run by start.sh in the
# background. The sweep logs the part in parts.csv (commit, times, wall, outcome, CPU).
. "$(dirname "$0")/common.sh"; shift
cd "$clone"
out=runs/$study; mkdir -p "$out"
exec .venv/bin/ramu sweep "$study" --out "$out" --no-progress >> "$out/sweep.log" 2>&1
