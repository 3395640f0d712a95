"""Atomic files: complete or absent, and with the permissions a plain open() would give."""

from __future__ import annotations

import os

import pytest

from deep.io import CsvLog, atomic_text, atomic_write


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


def test_a_csv_log_keeps_the_header_of_the_file_it_continues(tmp_path):
    path = tmp_path / "blocks.csv"
    path.write_text("step,loss\n1,0.5\n")  # written by a version that logged fewer columns
    log = CsvLog(path, ["step", "loss", "rss_mb"])
    log.write({"step": 2, "loss": 0.25, "rss_mb": 100.0})
    log.close()
    assert path.read_text() == "step,loss\n1,0.5\n2,0.25\n"
    new = CsvLog(tmp_path / "new.csv", ["step", "loss", "rss_mb"])
    new.write({"step": 1, "rss_mb": 7})
    new.close()
    assert (tmp_path / "new.csv").read_text().splitlines() == ["step,loss,rss_mb", "1,,7"]


def test_a_csv_log_refuses_a_file_with_columns_it_does_not_write(tmp_path):
    path = tmp_path / "blocks.csv"
    path.write_text("step,mystery\n1,2\n")
    with pytest.raises(ValueError, match="mystery"):
        CsvLog(path, ["step", "loss"])
