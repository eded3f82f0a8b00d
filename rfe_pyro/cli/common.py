"""What every command shares: the one-line errors, output-path checks, figure folders, the
help layout and the flags all commands take."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

__all__ = ["CLIError", "StepFailed", "COMMANDS", "Help", "add_force", "add_quiet",
           "check_file_target", "figure_format", "figure_folder", "copy_figures", "use_threads",
           "NEGATED_COLUMN", "add_wheel_flags", "wheel_columns_of"]

#: every --columns help's last words: a slip or force whose axis has the other sign
NEGATED_COLUMN = "; a minus sign negates a column of the other sign, e.g. alpha=-SA"


class CLIError(Exception):
    """An error to print as one line, without a traceback."""


class StepFailed(Exception):
    """A command run inside another (``rfe demo``'s steps) failed with exit ``code``, its
    own message printed already: the outer command exits with the same code."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def figure_format(path: Path, flag: str) -> str:
    """The image format a figure path asks for, or a one-line refusal."""
    from matplotlib.figure import Figure

    fmt = path.suffix.lstrip(".").lower()
    supported = Figure().canvas.get_supported_filetypes()
    if fmt not in supported:
        raise CLIError(f"{flag} {path}: unknown image format {path.suffix or '(none)'!r}; use "
                       f"one of {', '.join('.' + k for k in sorted(supported))}")
    return fmt


def figure_folder(section: str) -> str:
    """The folder (under the page's img/) that holds a section's figures."""
    return "results" if section == "demo" else "".join(
        c if c.isalnum() else "-" for c in section)


def check_file_target(path: Path, flag: str, force: bool, section: str | None = None,
                       ) -> None:
    """An output file path that can be written: not a folder, in a writable folder, and not
    an existing file unless ``force`` (it is replaced whole, by rename, when complete). With
    ``section``, the file is a shared page: only that section is replaced, so only an
    earlier section of that name needs ``force``."""
    import os

    from rfe_pyro.data.outputs import listing_output
    from rfe_pyro.data.validation import has_section

    if path.is_dir():
        raise CLIError(f"{flag} {path}: is a folder; give a file name, e.g. {path / 'out.csv'}")
    try:
        earlier = section is not None and has_section(path, section)
    except UnicodeDecodeError:
        raise CLIError(f"{flag} {path}: is not a text (Markdown) page; give a .md file") from None
    if earlier and not force:
        raise CLIError(f"{flag} {path}: holds a {section!r} section already; pass --force to "
                       "replace that section (the rest of the page stays), or give a new file")
    figures = path.parent / "img" / figure_folder(section) if section is not None else None
    if figures is not None and not earlier and not force and figures.is_dir() and any(
            figures.glob("*.png")):
        raise CLIError(f"{flag} {path}: {figures} holds figures this page's {section!r} "
                       "section did not write; pass --force to replace them, or give a page "
                       "in another folder")
    if (owner := listing_output(path)) is not None:
        folder, kind = owner
        raise CLIError(f"{flag} {path}: is a file of the rfe {kind} {folder} (its manifest "
                       f"lists it), which writing it would break, --force or not; give a "
                       f"file outside it")
    if section is None and path.exists() and not force:
        raise CLIError(f"{flag} {path}: exists; pass --force to replace it, or give a new "
                       "file name")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CLIError(f"{flag} {path}: cannot write in {parent} (permission denied)")


def copy_figures(src: Path, page: Path, section: str) -> list[str]:
    """Copy src/*.png into the section's figure folder beside a results page, each
    atomically; returns the links relative to the page."""
    import shutil

    from rfe_pyro.data.validation import atomic_path

    folder = figure_folder(section)
    img = page.parent / "img" / folder
    img.mkdir(parents=True, exist_ok=True)
    figs = sorted(src.glob("*.png"))
    for f in figs:
        with atomic_path(img / f.name) as tmp:
            shutil.copyfile(f, tmp)
    return [f"img/{folder}/{f.name}" for f in figs]


def finite(text: str) -> float:
    """argparse's type for a number option: a float, refused in argparse's one line when it
    is NaN or infinite (``float`` takes "nan", which passes every later comparison)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


#: the largest seed every generator takes (numpy's legacy seeding and Pyro's set_rng_seed)
SEED_MAX = 2**32 - 1


def seed_number(text: str) -> int:
    """argparse's type for ``--seed``: a whole number in [0, :data:`SEED_MAX`], refused in
    argparse's one line (``rfe demo --seed -1`` had simulated first, then failed in training
    with a second line)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid seed: {text!r} (a whole number)") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"seed {value} is outside 0 .. 2**32 - 1")
    return value


def use_threads(n: int) -> None:
    """Intra-op threads for this command's workload (set at its entry, never at import;
    more than one only as far as other processes leave cores free)."""
    from rfe_pyro.cli.threads import set_threads

    set_threads(n)


class Help(argparse.HelpFormatter):
    """Shows a flag's default only where it has one (no "(default: None)")."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("%(default)" not in text and action.default not in (None, False, argparse.SUPPRESS)
                and action.option_strings):
            text += " (default: %(default)s)"
        return text


def add_force(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true",
                   help=f"replace an earlier {what} at that path (it stays intact until the "
                   "new one is complete); folders of other kinds are never touched")


def add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks of errors")


#: each command and its line in `rfe --help`, in that order (the one home of those lines)
COMMANDS = {
    "tire": "evaluate a Magic Formula .tir file on a table, or plot it",
    "simulate": "simulate the maneuver dataset (paper Table I)",
    "train": "train the tire model and friction estimator by SVI",
    "evaluate": "score a trained run (Table II, references, figures)",
    "reference": "NUTS and exact posteriors vs the amortized VI",
    "demo": "simulate, train and evaluate in one go",
    "estimate": "friction on a measurement log: per sample and fused over time",
    "fusion-fit": "choose the fusion filter's settings on runs the estimator did not learn "
                  "from",
    "export": "the trained estimator as one TorchScript (.pt) or ONNX (.onnx) file",
}


def add_wheel_flags(parser: argparse.ArgumentParser, how: str) -> None:
    """--wheel-columns and --wheels, for a command that reads a log."""
    from rfe_pyro.data.schema import WHEELS

    parser.add_argument("--wheel-columns", metavar="PATTERN",
                        help="a log with a column per wheel, a row per instant: the pattern "
                        "of its column names, e.g. '{name}_{wheel}' for Fz_FL, Fz_FR, ...; "
                        f"columns it does not match (t, run_id) belong to every wheel; {how} "
                        "(--columns maps the names before the wheel's)")
    parser.add_argument("--wheels", metavar="LIST",
                        help=f"the wheels of --wheel-columns (default {','.join(WHEELS)})")


def wheel_columns_of(args: argparse.Namespace):
    """The layout of --wheel-columns and --wheels, or None (a row per tire)."""
    from rfe_pyro.data.wide import WheelColumns

    if args.wheel_columns is None:
        if args.wheels is not None:
            raise CLIError("--wheels: names the wheels of --wheel-columns; pass that too "
                           "(e.g. --wheel-columns '{name}_{wheel}')")
        return None
    try:
        layout = WheelColumns(args.wheel_columns)
    except ValueError as exc:
        raise CLIError(f"--wheel-columns: {exc}") from None
    if args.wheels is None:
        return layout
    try:
        return WheelColumns(layout.pattern, tuple(w.strip() for w in args.wheels.split(",")))
    except ValueError as exc:
        raise CLIError(f"--wheels: {exc}") from None
