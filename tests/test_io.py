"""Atomic files: complete or absent, and with the permissions a plain open() would give."""

from __future__ import annotations

import os

import pytest

from deep.io import atomic_text, atomic_write


def test_atomic_files_get_the_umask_permissions_not_mkstemps_0600(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_text("x\n", tmp_path / "a.txt")
        with open(tmp_path / "b.txt", "w") as f:
            f.write("x\n")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o644


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    atomic_text("old\n", tmp_path / "a.txt")

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "a.txt", broken)
    assert (tmp_path / "a.txt").read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
