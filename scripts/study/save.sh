#!/usr/bin/env bash
# save.sh STUDY: copy STUDY's sweep directory (checkpoints included) to study-state/STUDY/sweep/, with the
# sweep paused for the copy so that every checkpoint and log is one block's. Commit it before the
# session ends: machines are not always kept from one session to the next, and a new one starts from it.
. "$(dirname "$0")/common.sh"; shift
run="$clone/runs/$study"
# A part paused by hand (the test suite, a benchmark) stays paused: the snapshot does not resume it.
paused=0; [ "$(tail -1 "$run/pauses.csv" 2>/dev/null | cut -d, -f1)" = pause ] && paused=1
[ $paused = 1 ] || "$root/scripts/study/pause.sh" "$study" pause "snapshot to study-state/$study/sweep"
rm -rf "$state/sweep.new" && cp -a "$run" "$state/sweep.new"
[ $paused = 1 ] || "$root/scripts/study/pause.sh" "$study" resume "snapshot to study-state/$study/sweep"
cp "$run/pauses.csv" "$state/sweep.new/pauses.csv"
find "$state/sweep.new" \( -name .lock -o -name '.*.tmp*' \) -delete
rm -rf "$state/sweep" && mv "$state/sweep.new" "$state/sweep"
du -sh "$state/sweep"
