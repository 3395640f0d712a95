"""Files at the edges: atomic writes, append-only CSV logs that a resumed run can truncate (no torch:
the torch files are deep/run/checkpoint.py)."""

from __future__ import annotations

import csv
import errno
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class NoSpaceLeft(ValueError):
    """A write failed because the file system is full (a ValueError: the CLI prints it as one line)."""


NEARLY_FULL = 64 * 2**20  # bytes: below this, a failed write is taken to be the full disk's doing


def free_bytes(path: Path) -> int:
    return shutil.disk_usage(path).free


def atomic_write_many(items: Sequence[tuple[Path, Callable[[Path], None]]], suffix: str = ".tmp") -> None:
    """Write each (path, write) via ``write(tmp)`` to a temporary file beside ``path`` and fsync it;
    once all are written, os.replace each onto its path. Readers see an old file or the complete new
    one, never a half-written one; a stacked run's K checkpoints change together (a kill can only fall
    between the renames, not between the writes). ``suffix`` ends the temporary files' names (e.g.
    ".tmp.mp4" for writers that pick the format from the extension)."""
    written: list[tuple[str, Path]] = []
    try:
        for path, write in items:
            path = Path(path)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
            os.close(fd)
            written.append((tmp, path))
            write(Path(tmp))
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 -> what open() would have given
        for tmp, path in written:
            os.replace(tmp, path)
    except BaseException as e:
        for tmp, _ in written:
            Path(tmp).unlink(missing_ok=True)
        # torch.save reports a full disk as "enforce fail ... unexpected pos", never as ENOSPC.
        full = getattr(e, "errno", None) == errno.ENOSPC or (
            isinstance(e, (OSError, RuntimeError)) and written and free_bytes(written[-1][1].parent) < NEARLY_FULL)
        if full:
            path = written[-1][1]
            raise NoSpaceLeft(f"no space left on device writing {path}; the previous {path.name} is kept: free "
                              "some space, then run the command again (a run resumes from its last "
                              "checkpoint)") from None  # fmt: skip
        raise


def atomic_write(path: Path, write: Callable[[Path], None], suffix: str = ".tmp") -> None:
    """``atomic_write_many`` of one file."""
    atomic_write_many([(path, write)], suffix)


UTC_FORMAT = "%Y-%m-%dT%H:%M:%SZ"  # the logs' timestamps: config.json's resume history, a sweep's parts.csv


def utc(seconds: float) -> str:
    """``seconds`` since the epoch as UTC in UTC_FORMAT (whole seconds)."""
    return time.strftime(UTC_FORMAT, time.gmtime(seconds))


ERROR_FILE = "error.json"


def write_error(run_dir: Path, error: str, **fields) -> None:
    """run_dir/error.json: why the run failed ({"error": ..., "time": ..., **fields}), written atomically."""
    record = {**fields, "error": error, "time": time.time()}
    atomic_text(json.dumps(record, indent=2) + "\n", Path(run_dir) / ERROR_FILE)


def atomic_text(text: str, path: Path) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def csv_text(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """A CSV table as text, as csv.writer writes it (its digest can be recorded before it is written)."""
    buffer = io.StringIO(newline="")
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


def atomic_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence]) -> None:
    text = csv_text(header, rows)
    atomic_write(path, lambda tmp: tmp.write_bytes(text.encode()))


def append_row(path: Path, fields: Sequence[str], row: dict) -> None:
    """Append ``row`` (by name; missing fields empty) to the CSV log at ``path``, its header first if the
    file is new, flushed to disk: a log of a few rows, each one short durable append."""
    path = Path(path)
    new = not path.exists()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fields)
        if new:
            writer.writeheader()
        writer.writerow(row)
        f.flush()
        os.fsync(f.fileno())


class CsvLog:
    """Append-only CSV, flushed after every row. ``truncate_to`` restores the size recorded in a
    checkpoint, dropping rows a killed run wrote after it.

    A file that exists keeps its own header: a run resumed by a newer version that logs more columns
    goes on with the columns it has (rows are written by name), so its file stays one table. A file
    with a column ``header`` does not have is refused."""

    def __init__(self, path: Path, header: Sequence[str]) -> None:
        self.path, self.header = Path(path), list(header)
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new:
            with open(self.path, newline="") as f:
                existing = next(csv.reader(f), [])
            unknown = [c for c in existing if c not in self.header]
            if unknown:
                raise ValueError(f"{self.path} has columns this version does not write ({', '.join(unknown)})")
            self.header = existing
        self.file = open(self.path, "a", newline="")
        self.writer = csv.writer(self.file)
        if new:
            self.writer.writerow(self.header)
            self.file.flush()

    def write(self, row: dict) -> None:
        self.writer.writerow([row.get(k, "") for k in self.header])
        self.file.flush()

    def size(self) -> int:
        self.file.flush()
        return self.file.tell()

    @staticmethod
    def truncate(path: Path, size: int) -> None:
        if Path(path).exists():
            with open(path, "r+b") as f:
                f.truncate(size)

    def close(self) -> None:
        self.file.close()


def text_digest(text: str) -> str:
    """The sha256 of ``text`` as written to a file (UTF-8)."""
    return hashlib.sha256(text.encode()).hexdigest()


def prefix_digest(path: Path, size: int) -> str:
    """The sha256 of the first ``size`` bytes of ``path`` (a checkpoint records its logs' digests, so a
    resume can tell this run's history from another's of the same length)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        digest.update(f.read(size))
    return digest.hexdigest()


def file_digest(path: Path) -> str:
    """The sha256 of the whole file at ``path`` (equal to text_digest of the text written there)."""
    return prefix_digest(path, Path(path).stat().st_size)


def number(cell: str) -> float:
    """A CSV cell that must hold a finite number."""
    value = float(cell)
    if not math.isfinite(value):
        raise ValueError("not a finite number")
    return value


def integer(cell: str) -> int:
    """A CSV cell that must hold a whole number."""
    return int(cell)


def optional_number(cell: str) -> float | None:
    """A CSV cell that is empty (None) or holds a finite number (blocks.csv's metrics before updates)."""
    return None if cell == "" else number(cell)


def text(cell: str) -> str:
    return cell


def read_csv(path: Path, columns: dict[str, Callable[[str], object]]) -> list[dict]:
    """The rows of the CSV log at ``path``, each of ``columns`` converted by its function (other columns
    are left out). ValueError naming the file, and the line where it applies, for a missing file or
    column, a last row cut short (a killed write leaves no line end), a row with another number of
    cells than the header, or a cell its converter refuses: a damaged log is never read as numbers."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{path} is missing") from None
    if not raw:
        raise ValueError(f"{path} is empty (not even a header)")
    if not raw.endswith(b"\n"):
        last = raw.count(b"\n") + 1
        raise ValueError(f"{path} line {last}: the last row is cut short (no line end)")
    lines = csv.reader(raw.decode().splitlines())
    header = next(lines)
    absent = [c for c in columns if c not in header]
    if absent:
        raise ValueError(f"{path} has no column {', '.join(absent)} (its header: {','.join(header)})")
    where = {c: header.index(c) for c in columns}
    rows = []
    for line, cells in enumerate(lines, start=2):
        if len(cells) != len(header):
            raise ValueError(f"{path} line {line}: {len(cells)} cells, the header has {len(header)}")
        row = {}
        for column, convert in columns.items():
            try:
                row[column] = convert(cells[where[column]])
            except ValueError as e:
                raise ValueError(f"{path} line {line}: {column} {cells[where[column]]!r} is not valid "
                                 f"({e})") from None  # fmt: skip
        rows.append(row)
    return rows


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None if the file is absent; ValueError naming the file if it
    holds no JSON object (empty, cut short, or another value)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        value = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e}); it was not written by this program whole") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path} holds a JSON {type(value).__name__}, not an object")
    return value
