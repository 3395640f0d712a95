#!/usr/bin/env bash
# start.sh STUDY [--restore-only]: start this sitting's part of STUDY's sweep, in the background. If the
# machine still has the pinned clone and its runs, the sweep resumes them; on a new machine it re-creates
# the clone at the pinned commit (study-state/STUDY/PINNED) and restores the runs from the snapshot
# committed there (study-state/STUDY/sweep/). --restore-only: all of that but the start.
. "$(dirname "$0")/common.sh"; shift
pinned=$(cat "$state/PINNED")
if [ ! -d "$clone/.git" ]; then
  git clone -q "$root" "$clone"
  git -C "$clone" checkout -q --detach "$pinned"
fi
[ "$(git -C "$clone" rev-parse HEAD)" = "$pinned" ] || { echo "start.sh: $clone is not at $pinned" >&2; exit 1; }
if [ ! -x "$clone/.venv/bin/ramu" ]; then
  (cd "$clone" && python3 -m venv .venv && .venv/bin/pip install -q torch==2.13.0 && .venv/bin/pip install -q -e .)
fi
run="$clone/runs/$study"
restored=0
if [ ! -d "$run" ] && [ -d "$state/sweep" ]; then
  mkdir -p "$clone/runs" && cp -a "$state/sweep" "$run" && restored=1 && echo "start.sh: runs restored from $state/sweep"
fi
[ "${1:-}" = "--restore-only" ] && exit 0
if pgrep -f "ramu sweep $study " > /dev/null; then echo "start.sh: a part is already running" >&2; exit 1; fi
# A part killed with its session left only its start row in parts.csv; the sweep closes it at the last
# time a file of its runs was written. Runs restored from the snapshot carry the checkout's times: set
# them to the snapshot's (its last line in pauses.csv), where their kept work ends.
if [ $restored = 1 ]; then
  snap=$(grep snapshot "$run/pauses.csv" | tail -1 | cut -d, -f2)
  find "$run/runs" -type f -exec touch -d "$snap" {} +
fi
# Compiled kernels cut short by a kill can be left truncated in Inductor's cache: compile afresh (unless
# another study is running, whose processes use the cache).
pgrep -f "ramu sweep " > /dev/null || rm -rf /tmp/torchinductor_"$(id -un)"
STUDY_CLONE="$clone" setsid nohup nice -n 5 "$root/scripts/study/part.sh" "$study" > /dev/null 2>&1 < /dev/null &
echo "start.sh: part started; progress in $run/sweep.log and $run/runs/*/blocks.csv"
