# Sourced by the study scripts with the caller's arguments: the study's name (their first argument)
# and where its pieces live. The caller shifts the name off itself.
set -eu
[ $# -ge 1 ] || { echo "usage: $0 STUDY ..." >&2; exit 2; }
study=$1
root=$(cd "$(dirname "$0")/../.." && pwd)
state="$root/study-state/$study"   # PINNED and the committed snapshot, sweep/
clone=${STUDY_CLONE:-/work/study-$study}   # the pinned clone that runs it, its runs under runs/$study
