#!/usr/bin/env bash
# Copy the sweep's directory (checkpoints included) to sweep/ beside this script, with the sweep paused
# for the copy so that every checkpoint and log is one block's. Commit sweep/ before the session ends:
# machines are not always kept from one session to the next, and a new one starts from this copy.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
study=$(basename "$here")
run="${STUDY_CLONE:-/work/study-$study}/runs/$study"
"$here/pause.sh" pause "snapshot to study-state/$study/sweep"
rm -rf "$here/sweep.new" && cp -a "$run" "$here/sweep.new"
"$here/pause.sh" resume "snapshot to study-state/$study/sweep"
cp "$run/pauses.csv" "$here/sweep.new/pauses.csv"
find "$here/sweep.new" \( -name .lock -o -name '.*.tmp*' \) -delete
rm -rf "$here/sweep" && mv "$here/sweep.new" "$here/sweep"
du -sh "$here/sweep"
