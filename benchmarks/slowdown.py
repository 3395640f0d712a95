"""Does a run's update rate fall within one process, and why? Trains one run in this process (the CLI's
process settings) and after every block appends what could grow with the run to DIR/diagnostics.csv:
Python objects tracked by the collector and collections per generation, glibc's heap (mallinfo2:
bytes in use and free, free chunks, arenas), Dynamo's compiled frames and graph breaks, torch's
threads, and the seconds of a fixed reference workload (``Reference``: tells a slower machine from
a slower run). blocks.csv beside it has the rates, the phases' seconds, page faults, RSS, gc time and steal
(deep/run/train.py). ``--profile-blocks`` records py-spy profiles of those blocks' updates (collapsed
stacks), so a late block can be compared with an early one.

    python benchmarks/slowdown.py --out /tmp/slow --algo mpo --steps 37000 --threads 2 --compile \
        --profile-blocks 2 9
    python benchmarks/slowdown.py --summarize /tmp/slow

The summary compares the early blocks (after the first update block, which includes the compile)
with the last 3: the issue's test is last-3 mean >= 0.9 x early median.
"""

from __future__ import annotations

import argparse
import collections
import csv
import ctypes
import ctypes.util
import gc
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from deep.config import TWINS, RunConfig
from deep.run.process import keep_freed_memory
from deep.run.train import compiled_frames, train

DIAGNOSTIC_FIELDS = ("step", "time", "gc_objects", "gc_collections_0", "gc_collections_1", "gc_collections_2",
                     "heap_mb", "heap_in_use_mb", "heap_free_mb", "heap_free_chunks", "mmapped_mb", "arenas",
                     "compiled_frames", "graph_breaks", "torch_threads", "reference_gemm_s", "reference_copy_s")  # fmt: skip


class Reference:
    """A fixed workload timed after every block, in this process and on its threads: 10 float32
    (4, 1024, 256) x (4, 256, 256) bmm (the update's GEMMs in small) and a 64 MiB tensor copy (its
    memory traffic). If the update slows and these slow with it, the machine changed (a neighbour,
    the clock); if they hold while the update slows, the cause is in the run. Uses no generator."""

    def __init__(self) -> None:
        self.a, self.b = torch.ones(4, 1024, 256), torch.ones(4, 256, 256) / 256
        self.src, self.dst = torch.ones(16 * 2**20), torch.empty(16 * 2**20)

    def seconds(self) -> dict:
        start = time.perf_counter()
        for _ in range(10):
            torch.bmm(self.a, self.b)
        gemm = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(5):
            self.dst.copy_(self.src)
        return {"reference_gemm_s": gemm, "reference_copy_s": time.perf_counter() - start}


class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                      "fsmblks", "uordblks", "fordblks", "keepcost")]  # fmt: skip


def glibc_heap() -> dict:
    """mallinfo2 (main arena + others, glibc >= 2.33) and the arena count from malloc_info's XML."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.mallinfo2.restype = MallInfo2
    info = libc.mallinfo2()
    with tempfile.NamedTemporaryFile("r", suffix=".xml") as tmp:
        libc.fopen.restype, libc.fopen.argtypes = ctypes.c_void_p, [ctypes.c_char_p, ctypes.c_char_p]
        libc.malloc_info.argtypes, libc.fclose.argtypes = [ctypes.c_int, ctypes.c_void_p], [ctypes.c_void_p]
        stream = libc.fopen(tmp.name.encode(), b"w")
        libc.malloc_info(0, stream)
        libc.fclose(stream)
        arenas = tmp.read().count("<heap nr=")
    mb = 2**-20
    return {"heap_mb": info.arena * mb, "heap_in_use_mb": info.uordblks * mb, "heap_free_mb": info.fordblks * mb,
            "heap_free_chunks": info.ordblks, "mmapped_mb": info.hblkhd * mb, "arenas": arenas}  # fmt: skip


def diagnostics(step: int, reference: Reference) -> dict:
    from torch._dynamo.utils import counters

    stats = gc.get_stats()
    return {
        "step": step, "time": time.time(), "gc_objects": len(gc.get_objects()),
        **{f"gc_collections_{g}": stats[g]["collections"] for g in range(3)}, **glibc_heap(),
        "compiled_frames": compiled_frames(), "graph_breaks": sum(counters["graph_break"].values()),
        "torch_threads": torch.get_num_threads(), **reference.seconds(),
    }  # fmt: skip


def start_profile(out: Path, block: int, seconds: float) -> subprocess.Popen | None:
    """py-spy recording this process for ``seconds`` (collapsed stacks), or None without py-spy."""
    exe = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(exe).exists():
        print("slowdown: py-spy not found (pip install py-spy); no profile", file=sys.stderr)
        return None
    return subprocess.Popen([exe, "record", "--pid", str(os.getpid()), "--duration", str(int(seconds)),
                             "--rate", "25", "--format", "raw", "--nonblocking", "-o",
                             str(out / f"profile-block{block}.txt")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip


def run(args: argparse.Namespace) -> None:
    keep_freed_memory()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    config = RunConfig(args.task, algo=args.algo, steps=args.steps, seed=args.seed, threads=args.threads,
                       compile=args.compile, precision=args.precision, checkpoint_every=args.checkpoint_every,
                       **{k: v for k in ("hidden", "initial_steps", "block", "episode_steps", "estep_critic")
                          if (v := getattr(args, k)) is not None})  # fmt: skip
    path = out / "diagnostics.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, DIAGNOSTIC_FIELDS)
        writer.writeheader()
        profiles, reference = [], Reference()
        blocks = 0

        def on_block(step: int) -> None:
            nonlocal blocks
            writer.writerow(diagnostics(step, reference))
            f.flush()
            blocks += 1
            if blocks in args.profile_blocks:  # the next block: its collection (~1 s), then its updates
                profiles.append(start_profile(out, blocks, args.profile_seconds))

        train(config, out / "run", on_block=on_block, progress=not args.no_progress)
        for p in profiles:
            if p is not None:
                p.wait()


def self_time(profile: Path, top: int) -> list[tuple[str, float]]:
    """The functions with the most samples at the top of the stack (share of samples)."""
    counts: collections.Counter = collections.Counter()
    for line in profile.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if stack:
            counts[stack.split(";")[-1]] += int(n)
    total = sum(counts.values()) or 1
    return [(name, n / total) for name, n in counts.most_common(top)]


def summarize(out: Path, top: int) -> None:
    with open(out / "run" / "blocks.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["updates_per_s"]]
    rates = [float(r["updates_per_s"]) for r in rows]
    early = statistics.median(rates[1:4]) if len(rates) > 4 else float("nan")
    last = statistics.mean(rates[-3:])
    print(f"update blocks: {len(rates)}; rates: {', '.join(f'{r:.2f}' for r in rates)}")
    print(f"early median (blocks 2-4) {early:.2f}, last-3 mean {last:.2f}: ratio {last / early:.3f} "
          f"(steady if >= 0.9); all blocks within {max(abs(r / statistics.median(rates) - 1) for r in rates):.1%}"
          " of their median")  # fmt: skip
    keys = ("update_s", "collect_s", "between_blocks_s", "gc_s", "minor_faults", "rss_mb", "steal_share", "compiles")
    for r in (rows[1], rows[-1]):
        print(f"  step {r['step']}: " + ", ".join(f"{k} {float(r[k]):.3g}" for k in keys if r.get(k, "") != ""))
    with open(out / "diagnostics.csv") as f:
        diag = list(csv.DictReader(f))
    for d in (diag[1], diag[-1]):
        print(f"  after step {d['step']}: " + ", ".join(f"{k} {float(d[k]):.4g}" for k in DIAGNOSTIC_FIELDS[2:]
                                                       if d.get(k, "") != ""))  # fmt: skip
    for profile in sorted(out.glob("profile-block*.txt")):
        print(f"{profile.name}: " + "; ".join(f"{name} {share:.1%}" for name, share in self_time(profile, top)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="directory for run/, diagnostics.csv and profiles")
    parser.add_argument("--summarize", type=Path, metavar="DIR", help="print the summary of a finished DIR")
    parser.add_argument("--task", default="cartpole_swingup")
    parser.add_argument("--algo", default="mpo")
    parser.add_argument("--steps", type=int, default=37_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--hidden", type=int, default=None, help="network width (default the paper's)")
    parser.add_argument("--estep-critic", choices=TWINS, default=None,
                        help="E-step critic (default the reference's pessimistic; first is ~1.4x faster)")
    parser.add_argument("--initial-steps", type=int, default=None, help="default the paper's")
    parser.add_argument("--block", type=int, default=None, help="default the paper's")
    parser.add_argument("--episode-steps", type=int, default=None, help="default the task's")
    parser.add_argument("--checkpoint-every", type=int, default=3_000)
    parser.add_argument("--profile-blocks", type=int, nargs="*", default=[], help="blocks to profile (1 = first)")
    parser.add_argument("--profile-seconds", type=float, default=30.0)
    parser.add_argument("--top", type=int, default=8, help="functions per profile in the summary")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.summarize:
        summarize(args.summarize, args.top)
    elif args.out:
        run(args)
    else:
        parser.error("give --out DIR (run) or --summarize DIR")
    return 0


if __name__ == "__main__":
    sys.exit(main())
