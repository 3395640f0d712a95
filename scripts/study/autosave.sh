#!/usr/bin/env bash
# autosave.sh STUDY [MINUTES]: while STUDY's part runs, snapshot it every MINUTES (default 40) with
# save.sh and commit study-state/STUDY alone (nothing else staged goes in), so that a session cut off
# without warning loses at most MINUTES of the study. Run it in the background after start.sh.
. "$(dirname "$0")/common.sh"; shift
every=${1:-40}
cd "$root"
while sleep $((every * 60)) && pgrep -f "ramu sweep $study " > /dev/null; do
  while [ -e "$(git rev-parse --git-dir)/index.lock" ]; do sleep 5; done
  "$root/scripts/study/save.sh" "$study" > /dev/null
  git add -A "study-state/$study" && git commit -q -m "$study study: state at $(date -u +%FT%TZ)" -- "study-state/$study" \
    || echo "autosave.sh: commit failed at $(date -u +%FT%TZ)" >&2
done
