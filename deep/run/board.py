"""TensorBoard events mirroring a run's CSV logs (``ramu train --tensorboard``).

The CSVs (episodes.csv, blocks.csv) stay the source of truth. Every time training starts (new run or
``--resume``), RUN_DIR/tensorboard/ is rewritten from the CSVs as they stand (after a resume has
truncated them back to the checkpoint), then each new row is added as it is logged: the events always
hold exactly the CSVs' values, with no duplicates from a killed run's steps after its checkpoint.

Tags: ``episode/<column>`` and ``block/<column>`` for every column but ``step``, which is the x axis
(the environment step at the episode's or block's end). Empty cells (``updates_per_s`` of the initial
block, metrics of blocks without updates) are left out. ``tensorboard --logdir runs`` shows every run
under ``runs``, e.g. all runs of a sweep.
"""

from __future__ import annotations

import csv
import shutil
from collections.abc import Mapping
from pathlib import Path

from deep import config

BOARD_DIR = "tensorboard"
def scalars(row: Mapping[str, object], prefix: str) -> dict[str, float]:
    """One log row (CSV text or the values written to it) -> {"prefix/column": float value}.

    Every column but ``step``; empty cells ("" or None) are skipped.
    """
    return {f"{prefix}/{k}": float(v) for k, v in row.items() if k != "step" and v not in ("", None)}


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV log (empty if the file does not exist)."""
    if not Path(path).exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class BoardLog:
    """A SummaryWriter on RUN_DIR/tensorboard, first filled from the run's CSV logs.

    ``logs`` maps a tag prefix ("episode", "block") to its CSV path.
    """

    def __init__(self, run_dir: Path, logs: Mapping[str, Path]) -> None:
        if not config.tensorboard_available():
            raise ValueError(f"--tensorboard needs the tensorboard package: {config.TENSORBOARD_HINT}")
        from torch.utils.tensorboard import SummaryWriter

        log_dir = Path(run_dir) / BOARD_DIR
        shutil.rmtree(log_dir, ignore_errors=True)  # rebuilt from the CSVs, the source of truth
        self.writer = SummaryWriter(str(log_dir))
        for prefix, path in logs.items():
            for row in read_rows(path):
                self.add(prefix, row)

    def add(self, prefix: str, row: Mapping[str, object]) -> None:
        """Add one log row (as written to its CSV) at its ``step``."""
        step = int(float(row["step"]))
        for tag, value in scalars(row, prefix).items():
            self.writer.add_scalar(tag, value, step)

    def close(self) -> None:
        self.writer.close()
