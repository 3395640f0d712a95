#!/usr/bin/env bash
# Start this sitting's part of the robustness sweep, in the background. If the machine still has the
# pinned clone and its runs, the sweep resumes them; on a new machine it re-creates the clone at the
# pinned commit (PINNED) and restores the runs from the snapshot committed beside this script (sweep/).
# start.sh --restore-only: all of that but the start.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
clone=${STUDY_CLONE:-/work/robustness-study}
pinned=$(cat "$here/PINNED")
if [ ! -d "$clone/.git" ]; then
  git clone -q "$(git -C "$here" rev-parse --show-toplevel)" "$clone"
  git -C "$clone" checkout -q --detach "$pinned"
fi
[ "$(git -C "$clone" rev-parse HEAD)" = "$pinned" ] || { echo "start.sh: $clone is not at $pinned" >&2; exit 1; }
if [ ! -x "$clone/.venv/bin/ramu" ]; then
  (cd "$clone" && python3 -m venv .venv && .venv/bin/pip install -q torch==2.13.0 && .venv/bin/pip install -q -e .)
fi
run="$clone/runs/robustness"
restored=0
if [ ! -d "$run" ] && [ -d "$here/sweep" ]; then
  mkdir -p "$clone/runs" && cp -a "$here/sweep" "$run" && restored=1 && echo "start.sh: runs restored from $here/sweep"
fi
[ "${1:-}" = "--restore-only" ] && exit 0
if pgrep -f "robustness/part.sh|ramu sweep robustness" > /dev/null; then echo "start.sh: a part is already running" >&2; exit 1; fi
# A part that ended with its session left only its start line: close it where its kept work ends, at its
# last block's time, or, for runs restored from the snapshot (whose files carry the checkout's times and
# whose later blocks are lost), at the snapshot's time in pauses.csv.
if [ -f "$run/parts.csv" ]; then
  python3 - "$run" "$restored" <<'PY'
import csv, datetime, pathlib, sys
run, restored = pathlib.Path(sys.argv[1]), sys.argv[2] == "1"
rows = list(csv.DictReader(open(run / "parts.csv")))
closed = {r["start_utc"] for r in rows if r["event"] in ("end", "killed")}
if restored:
    snapshots = [r["utc"] for r in csv.DictReader(open(run / "pauses.csv")) if r["why"].startswith("snapshot")]
    end = datetime.datetime.strptime(snapshots[-1], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=datetime.timezone.utc)
else:
    last = max(p.stat().st_mtime for p in run.glob("runs/*/blocks.csv"))
    end = datetime.datetime.fromtimestamp(last, datetime.timezone.utc)
with open(run / "parts.csv", "a", newline="") as f:
    for r in rows:
        if r["event"] == "start" and r["start_utc"] not in closed:
            start = datetime.datetime.strptime(r["start_utc"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=datetime.timezone.utc)
            stop = max(end, start)  # a snapshot older than the part: none of its work was kept
            wall = int((stop - start).total_seconds())
            csv.writer(f).writerow(["killed", r["commit"], r["start_utc"], stop.strftime("%Y-%m-%dT%H:%M:%SZ"), wall, "", r["cpu"]])
PY
fi
# Compiled kernels cut short by a kill can be left truncated in Inductor's cache: compile afresh.
rm -rf /tmp/torchinductor_"$(id -un)"
STUDY_CLONE="$clone" setsid nohup "$here/part.sh" > /dev/null 2>&1 < /dev/null &
echo "start.sh: part started; progress in $run/sweep.log and $run/runs/*/blocks.csv"
