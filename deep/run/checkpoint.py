"""Torch files of a run: checkpoints and policies, written atomically and loaded without running code."""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Sequence
from pathlib import Path

import torch

from deep.io import atomic_write_many


def atomic_torch_save_all(items: Sequence[tuple[Path, object]]) -> None:
    """``torch.save`` each (path, obj); all files appear together (``atomic_write_many``)."""
    atomic_write_many([(path, lambda tmp, obj=obj: torch.save(obj, tmp)) for path, obj in items])


def load_checkpoint(path: Path, mmap: bool = False) -> dict:
    """``torch.load`` with ``weights_only=True``: tensors and plain containers (dict, list, tuple, str,
    numbers) only, so a run directory received from someone else cannot execute code when resumed.
    Anything else (a pickled object, or a checkpoint written before 2026-12-15, which held numpy
    arrays) raises ValueError naming the file; nothing in it is run. ``mmap``: map the tensors instead
    of reading them (a cheap look at the small entries of a large checkpoint).
    """
    if Path(path).is_file() and not zipfile.is_zipfile(path):  # torch.save writes zip archives
        raise ValueError(f"{path}: cannot read it (not a torch file): the file is truncated or damaged")
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except (RuntimeError, EOFError) as e:  # a truncated or overwritten file
        first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: cannot read it ({first_line}): the file is truncated or damaged") from None
    except pickle.UnpicklingError as e:
        first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"{path}: refusing to load: it holds Python objects other than tensors and plain containers "
            f"({first_line}). Checkpoints are loaded with weights_only=True, so that a run directory from "
            "elsewhere cannot run code; checkpoints of versions before 2026-12-15 (numpy arrays inside) "
            "cannot be resumed by this version."
        ) from None
