"""A file built beside its target: renamed into place whole, with an ordinary file's mode."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rfe_pyro.data.validation import atomic_path


def test_a_written_file_has_the_mode_an_ordinary_write_gives(tmp_path: Path) -> None:
    mask = os.umask(0o027)  # a mask of its own, so that 0600 and 0666 & ~mask differ
    try:
        with atomic_path(tmp_path / "out.csv") as tmp:
            tmp.write_text("a,b\n")
    finally:
        os.umask(mask)
    assert (tmp_path / "out.csv").stat().st_mode & 0o777 == 0o640  # not the temporary 0600


def test_a_failed_write_leaves_nothing(tmp_path: Path) -> None:
    (tmp_path / "out.csv").write_text("earlier\n")
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "out.csv") as tmp:
            tmp.write_text("half")
            raise RuntimeError("the writer failed")
    assert os.listdir(tmp_path) == ["out.csv"]
    assert (tmp_path / "out.csv").read_text() == "earlier\n"


def test_folders_made_for_a_file_go_again_when_its_write_fails(tmp_path: Path) -> None:
    # a new folder for the output is made; a failure leaves none of it, while a folder that
    # was there, or that another writer filled meanwhile, stays
    (tmp_path / "kept").mkdir()
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "kept" / "new" / "deeper" / "out.csv"):
            raise RuntimeError("the writer failed")
    assert os.listdir(tmp_path) == ["kept"] and os.listdir(tmp_path / "kept") == []
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "new" / "deeper" / "out.csv"):
            (tmp_path / "new" / "other.txt").write_text("someone else's\n")
            raise RuntimeError("the writer failed")
    assert sorted(os.listdir(tmp_path / "new")) == ["other.txt"]
    with atomic_path(tmp_path / "made" / "out.csv") as tmp:
        tmp.write_text("a\n")
    assert (tmp_path / "made" / "out.csv").read_text() == "a\n"
