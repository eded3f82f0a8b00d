"""What the benchmark scripts share: the results-page options (--results PAGE, --section,
--force), writing their section, the folder name of a configuration's runs, and the cells
of their coverage tables."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from rfe_pyro.data.validation import has_section


def add_page_arguments(ap: argparse.ArgumentParser, section: str) -> None:
    ap.add_argument("--results", type=Path,
                    help="also write the tables into a section of this page "
                         "(docs/results.md); other sections stay")
    ap.add_argument("--section", default=section,
                    help="the section's name on the page (one per invocation)")
    ap.add_argument("--force", action="store_true", help="replace an earlier section")


def add_runs_and_logs(ap: argparse.ArgumentParser) -> None:
    """RUN ... (run folders of rfe train) and --data LOG ... (logs with mu scored by each)."""
    ap.add_argument("runs", type=Path, nargs="+", help="run folders of rfe train")
    ap.add_argument("--data", type=Path, nargs="*", default=[],
                    help="more logs with mu (.parquet), scored by every run")


def check_page(args: argparse.Namespace) -> None:
    """Refuse, before any work, a page whose section this would replace without --force."""
    if args.results is None:
        return
    args.results = args.results.absolute()
    if has_section(args.results, args.section) and not args.force:
        raise SystemExit(f"--results {args.results}: holds a {args.section!r} section "
                         "already; pass --force to replace it")


def write_page(args: argparse.Namespace, heading: str, about: str, lines: list[str]) -> None:
    """With --results, write ``lines`` (a table) under ``heading`` into the page's section,
    after a line naming the command that wrote it and ``about`` it."""
    if args.results is None:
        return
    from rfe_pyro.data.validation import write_section

    script = Path(sys.argv[0]).name
    write_section(args.results, args.section, "\n".join([
        f"## {heading}", "", f"Written by `python benchmarks/{script} "
        + shlex.join(sys.argv[1:]) + f"`{about}", "", *lines]))
    print(f"wrote the {args.section} section of {args.results}")


def slug(text: str, limit: int | None = None) -> str:
    """A folder name for a configuration: its letters and digits, the rest as "-". A text
    longer than ``limit`` (if given) keeps its first characters and a digest of the whole,
    so that two configurations sharing a long prefix never share a folder."""
    import hashlib

    name = "".join(c if c.isalnum() else "-" for c in text).strip("-")
    if limit is None or len(name) <= limit:
        return name
    return f"{name[:limit - 9]}-{hashlib.sha1(text.encode()).hexdigest()[:8]}"


#: the central intervals' levels in %, as `rfe evaluate` names them in metrics.json
NOMINAL = (68, 95, 99)


def coverage_cell(c: list[float]) -> str:
    """Coverages (fractions) at 68 / 95 / 99 % as one cell, in %."""
    return " / ".join(f"{100 * v:.1f}" for v in c)


def spread_cell(v: np.ndarray, fmt: str) -> str:
    """mean (sd) [min, max] of ``v`` as one cell (sd 0 for one value)."""
    return (f"{format(v.mean(), fmt)} ({format(v.std(ddof=1) if len(v) > 1 else 0.0, fmt)}) "
            f"[{format(v.min(), fmt)}, {format(v.max(), fmt)}]")


def within_points(cov_pct: np.ndarray, points: float = 4.0) -> np.ndarray:
    """Per row of coverages in % at 68 / 95 / 99: within ``points`` of nominal at every level
    (the small scale's target is 4)."""
    return np.all(np.abs(cov_pct - np.array(NOMINAL)) <= points, axis=1)
