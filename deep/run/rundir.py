"""A run directory nothing can corrupt: one writer at a time, new runs only in empty folders, and no
leftovers of interrupted writes (docs/deep.md, "The run-directory contract").

The lock is ``fcntl.flock`` on DIR/.lock: the kernel releases it when the holding process ends, however
it ends (SIGKILL included), so a killed run never leaves a stale lock behind. The file holds the
holder's pid and command for the message a second writer gets. Locks nest within one process (a sweep
worker trains, then evaluates into the same run directory).
"""

from __future__ import annotations

import fcntl
import os
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from functools import cache
from pathlib import Path

LOCK_FILE = ".lock"
TEMPORARY_MARK = ".tmp"  # deep.io.atomic_write_many's temporary files: ".<name>.<random>.tmp[.ext]"
_held: dict[Path, list] = {}  # resolved directory -> [open file descriptor, nesting depth]


class RunDirectoryBusy(ValueError):
    """Another process is writing the directory (a ValueError: the CLI prints it as one line)."""


def _acquire(directory: Path, what: str) -> None:
    if directory in _held:
        _held[directory][1] += 1
        return
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{directory} is a file, not a directory; nothing was written: give a folder")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:  # read-only, immutable, not ours, or a full disk
        raise ValueError(f"cannot write into {directory} ({e.strerror}); nothing was written") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise RunDirectoryBusy(f"{directory} is being written by {holder}; nothing was changed: wait for it to "
                               "finish (or stop it), or write elsewhere") from None  # fmt: skip
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({what})\n".encode(), 0)
    except OSError as e:
        os.close(fd)
        raise ValueError(f"cannot write into {directory} ({e.strerror}); nothing was written") from None
    _held[directory] = [fd, 1]


def _release(directory: Path) -> None:
    entry = _held[directory]
    entry[1] -= 1
    if entry[1] == 0:
        del _held[directory]
        os.close(entry[0])  # closing the descriptor drops the flock


@contextmanager
def exclusive(directories: Sequence[Path], what: str) -> Iterator[None]:
    """Hold the write lock of every directory (created if absent) for the block; ``what`` names the
    holder in a refused writer's message (e.g. "ramu train"). All or nothing: if one directory is
    busy, none is kept locked and RunDirectoryBusy names it."""
    taken: list[Path] = []
    try:
        for directory in directories:
            resolved = Path(directory).resolve()
            _acquire(resolved, what)
            taken.append(resolved)
        yield
    finally:
        for directory in reversed(taken):
            _release(directory)


def enclosing_run(path: Path) -> Path | None:
    """The run directory (a directory holding config.json) that ``path`` is or lies in, nearest first;
    None outside every run."""
    for directory in (Path(path).resolve(), *Path(path).resolve().parents):
        if (directory / "config.json").is_file():
            return directory
    return None


def writer_directory(run_dir: Path, target: Path) -> Path:
    """The directory whose lock a command writing into ``target`` (a directory) must hold: the run
    directory that ``target`` lies in (this run's or another's: one writer per run), else ``target``."""
    return enclosing_run(target) or Path(target)


def check_output_file(path: Path, flag: str, force: bool) -> None:
    """Refuse to write ``path`` over a run directory's own files (anything at its top level), force or
    not, and over any other existing file unless ``force``; ValueError naming ``flag``."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; give a file")
    if not path.exists():
        return
    run = enclosing_run(path.parent)
    if run is not None and path.parent.resolve() == run:
        raise ValueError(f"{flag} {path} is a file of the run directory {run}; nothing was written: write elsewhere")
    if not force:
        raise ValueError(f"{flag} {path} exists; nothing was written: --force replaces it (keeping the old one "
                         f"beside it as {path.name}.previous-UTC) or give another {flag}")  # fmt: skip


def keep_previous(paths: Sequence[Path], now: str) -> list[Path]:
    """Move each existing path aside to NAME.previous-``now`` (a UTC stamp), so that a forced write
    keeps the result it replaces; returns where they went."""
    kept = []
    for path in map(Path, paths):
        if path.exists():
            kept.append(path.rename(path.with_name(f"{path.name}.previous-{now}")))
    return kept


def holds_lock(directory: Path) -> bool:
    """Whether this process holds ``directory``'s write lock."""
    return Path(directory).resolve() in _held


def require_new(directory: Path, flag: str = "--out") -> None:
    """Refuse a directory that is a file, or that holds anything (but a lock file): a new run never
    writes over files it did not make. The message says how to resume or where to write instead."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{flag} {directory} is a file, not a directory")
    if not directory.exists():
        return
    held = sorted(p.name for p in directory.iterdir() if p.name != LOCK_FILE)
    if held:
        shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
        if (directory / "checkpoint.pt").exists():
            hint = f"it holds a run: resume it with --resume {directory}"
        elif (directory / "policy.pt").exists():
            hint = ("it holds a trained run whose checkpoint was removed (a finished sweep run: it cannot be "
                    "extended)")  # fmt: skip
        elif (directory / "config.json").exists():
            hint = (f"it holds a run stopped before its first checkpoint, which cannot be resumed: remove it "
                    f"(rm -r {directory}) and train again")  # fmt: skip
        else:
            hint = "it is not a run directory"
        raise ValueError(f"{flag} {directory} is not empty ({shown}): {hint}, or choose another {flag}")


def remove_interrupted_writes(directory: Path) -> list[Path]:
    """Delete the temporary files that killed atomic writes left in ``directory`` (call it holding the
    lock, so no live writer's file goes); returns what was removed."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.iterdir() if p.name.startswith(".") and TEMPORARY_MARK in p.name and p.is_file()]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


@cache
def source_commit() -> str | None:
    """The git commit of the code that runs (``-dirty`` if tracked files differ from it), or None
    outside a git checkout: recorded in config.json with each part of a run."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10)  # fmt: skip
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty else "")
