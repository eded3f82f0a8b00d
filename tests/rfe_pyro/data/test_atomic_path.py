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
