"""The results-page options the benchmark scripts share: --results PAGE, --section, --force."""

from __future__ import annotations

import argparse
from pathlib import Path

from rfe_pyro.data.validation import has_section


def add_page_arguments(ap: argparse.ArgumentParser, section: str) -> None:
    ap.add_argument("--results", type=Path,
                    help="also write the tables into a section of this page "
                         "(docs/results.md); other sections stay")
    ap.add_argument("--section", default=section,
                    help="the section's name on the page (one per invocation)")
    ap.add_argument("--force", action="store_true", help="replace an earlier section")


def check_page(args: argparse.Namespace) -> None:
    """Refuse, before any work, a page whose section this would replace without --force."""
    if args.results is None:
        return
    args.results = args.results.absolute()
    if has_section(args.results, args.section) and not args.force:
        raise SystemExit(f"--results {args.results}: holds a {args.section!r} section "
                         "already; pass --force to replace it")
