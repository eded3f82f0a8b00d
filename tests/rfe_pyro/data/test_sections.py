"""A page shared by commands (docs/results.md): each replaces only its own section."""

from __future__ import annotations

import pytest

from rfe_pyro.cli.common import CLIError, check_file_target
from rfe_pyro.data.validation import has_section, write_section


def test_sections_replace_only_their_own_part(tmp_path) -> None:
    page = tmp_path / "results.md"
    write_section(page, "demo", "## demo\n\nfirst")
    write_section(page, "study", "## study\n\ntable")
    text = page.read_text()
    assert text.startswith("# Results\n") and text.index("first") < text.index("table")
    page.write_text(page.read_text() + "\na note someone added\n")
    write_section(page, "demo", "## demo\n\nsecond")
    text = page.read_text()
    assert "second" in text and "first" not in text
    assert "table" in text and "a note someone added" in text
    assert text.index("second") < text.index("table")  # replaced in place
    assert has_section(page, "study") and not has_section(page, "peers")


def test_a_broken_section_is_refused_and_the_page_kept(tmp_path) -> None:
    page = tmp_path / "results.md"
    write_section(page, "demo", "body")
    broken = page.read_text().replace("<!-- rfe end demo -->", "")
    page.write_text(broken)
    with pytest.raises(ValueError, match="no end marker"):
        write_section(page, "demo", "new")
    assert page.read_text() == broken
    assert [p.name for p in tmp_path.iterdir()] == ["results.md"]  # no temporary left


def test_an_earlier_section_needs_force_another_does_not(tmp_path) -> None:
    page = tmp_path / "results.md"
    write_section(page, "study", "table")
    check_file_target(page, "--results", False, section="demo")  # appends: allowed
    write_section(page, "demo", "run")
    with pytest.raises(CLIError, match="holds a 'demo' section already; pass --force"):
        check_file_target(page, "--results", False, section="demo")
    check_file_target(page, "--results", True, section="demo")
    with pytest.raises(CLIError, match="exists; pass --force"):
        check_file_target(page, "--out", False)  # a whole file still needs force


def test_a_binary_file_is_refused_as_a_page(tmp_path) -> None:
    png = tmp_path / "figure.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(CLIError, match="is not a text"):
        check_file_target(png, "--results", False, section="demo")
    assert png.read_bytes() == b"\x89PNG\r\n\x1a\n\xff\xfe"


def test_figures_the_section_did_not_write_need_force(tmp_path) -> None:
    page = tmp_path / "results.md"
    mine = tmp_path / "img" / "trailer"
    mine.mkdir(parents=True)
    (mine / "fig7_slip_distribution.png").write_bytes(b"a user's figure")
    with pytest.raises(CLIError, match="holds figures this page's 'trailer' section did not"):
        check_file_target(page, "--results", False, section="trailer")
    check_file_target(page, "--results", False, section="demo")  # its folder is empty
    check_file_target(page, "--results", True, section="trailer")


def _write_many(page: str, tag: str, n: int, start) -> None:
    start.wait()  # both writers begin together
    for i in range(n):
        write_section(page, f"{tag}{i}", f"## {tag} {i}")


def test_commands_that_write_one_page_at_once_lose_no_section(tmp_path) -> None:
    import multiprocessing

    page = tmp_path / "results.md"
    ctx = multiprocessing.get_context("spawn")
    start = ctx.Barrier(2)
    procs = [ctx.Process(target=_write_many, args=(str(page), tag, 150, start))
             for tag in "ab"]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    missing = [f"{t}{i}" for t in "ab" for i in range(150) if not has_section(page, f"{t}{i}")]
    assert missing == []  # without the lock, measured: 59-139 of the 300 lost
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.md"]


def test_the_contents_list_every_section_in_page_order(tmp_path) -> None:
    from rfe_pyro.data.validation import CONTENTS_MARKERS

    page = tmp_path / "results.md"
    write_section(page, "k-hat, cont", "## Where k-hat comes from\n\nA")
    write_section(page, "k-hat, disc", "## Where k-hat comes from\n\n### sub\n\nB")
    write_section(page, "a | b", "no heading")
    text = page.read_text()
    assert text.startswith("# Results\n\n" + CONTENTS_MARKERS[0])
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert rows == ["| 1 | k-hat, cont | Where k-hat comes from |",
                    "| 2 | k-hat, disc | Where k-hat comes from |", "| 3 | a \\| b |  |"]
    # rebuilt, not added again, when a section is rewritten; text outside kept
    page.write_text(text + "\na note someone added\n")
    write_section(page, "k-hat, cont", "## Renamed\n\nC")
    text = page.read_text()
    assert text.count(CONTENTS_MARKERS[0]) == 1 and "| 1 | k-hat, cont | Renamed |" in text
    assert "a note someone added" in text and "\nA\n" not in text
    # a page without a title line gets its contents on top; the sections are not touched
    bare = tmp_path / "bare.md"
    bare.write_text("intro\n")
    write_section(bare, "one", "## One")
    assert bare.read_text().startswith(CONTENTS_MARKERS[0]) and "intro\n" in bare.read_text()
