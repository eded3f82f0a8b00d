"""The ``rfe`` command line. The only package of rfe_pyro that may import concrete models
and guides; each subcommand turns its arguments into a config and calls library code.

A module per group of commands, each with its ``add_*`` (the command's options) and its
command: :mod:`~rfe_pyro.cli.simulation` (tire, simulate), :mod:`~rfe_pyro.cli.train`,
:mod:`~rfe_pyro.cli.scoring` (evaluate, reference), :mod:`~rfe_pyro.cli.demo` and
:mod:`~rfe_pyro.cli.field` (estimate, fusion-fit, export); :mod:`~rfe_pyro.cli.common` holds
what they share. Here: the parser, which builds only the options of the command run, and
:func:`main`, which turns errors into exit codes."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence

from rfe_pyro.cli.common import COMMANDS, CLIError, Help, StepFailed

__all__ = ["main", "build_parser", "COMMANDS"]


def _adders() -> dict:
    from rfe_pyro.cli.demo import add_demo
    from rfe_pyro.cli.field import add_estimate, add_export, add_fusion_fit
    from rfe_pyro.cli.scoring import add_evaluate, add_reference
    from rfe_pyro.cli.simulation import add_simulate, add_tire
    from rfe_pyro.cli.train import add_train

    return {"tire": add_tire, "simulate": add_simulate, "train": add_train,
            "evaluate": add_evaluate, "reference": add_reference, "demo": add_demo,
            "estimate": add_estimate, "fusion-fit": add_fusion_fit, "export": add_export}


class _Parser(argparse.ArgumentParser):
    """argparse's parser whose refusal is one line, as every other refusal of ``rfe`` is:
    argparse prints the command's whole usage first (11 lines for ``rfe estimate``), which
    buried the line that says what is wrong; the line names where the usage is instead."""

    #: the command being parsed, on the top-level parser: argparse refuses a command's
    #: unknown option there, whose usage is the command's
    command: str | None = None

    def error(self, message: str):
        where = f"{self.prog} {self.command}" if self.command else self.prog
        self.exit(2, f"{self.prog}: error: {message} (see {where} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``rfe`` parser, every command's options built; with ``command``, that command's
    alone, the others listed by their line only: what a command's options need (the
    registry's parts import torch and Pyro, `rfe reference`'s defaults ArviZ) is imported
    only for the command run, so `rfe --help` answers in a fraction of a second."""
    p = _Parser(prog="rfe", description="Road friction estimation on Pyro.",
                formatter_class=Help)
    p.command = command
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    adders = _adders()
    for name, line in COMMANDS.items():
        if command is None or name == command:
            adders[name](sub)
        else:
            sub.add_parser(name, help=line)
    return p


def _command_in(argv: Sequence[str]) -> str:
    """The command ``argv`` names (its first word that is not an option: ``rfe`` itself has
    flags only), or "" where it names none (``rfe --help``) or an unknown one: then every
    command is listed by its line only and argparse answers."""
    word = next((a for a in argv if not a.startswith("-")), "")
    return word if word in COMMANDS else ""


#: exit code for a user's mistake (as argparse uses), an interrupt (128 + SIGINT) and a
#: closed output pipe (128 + SIGPIPE)
EXIT_USAGE, EXIT_INTERRUPT, EXIT_PIPE, EXIT_TERMINATED = 2, 130, 141, 143


class Terminated(KeyboardInterrupt):
    """SIGTERM (``timeout``, ``kill``, a scheduler's or CI's cancel) raised where the command
    is, so that it stops as Ctrl-C stops it: every output under construction removed and
    its workers stopped. Python's default for SIGTERM ends the process at once, which left
    the hidden folder being built beside the target (a paper-scale run's: hundreds of MB)."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


@contextlib.contextmanager
def _sigterm_stops() -> Iterator[None]:
    """SIGTERM raises :class:`Terminated` while a command runs (the handler as it was after:
    ``main`` called from Python, as the tests do, leaves its process's handler alone)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set a handler
        return
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _user_errors() -> tuple[type[BaseException], ...]:
    from rfe_pyro.data.outputs import OutputError
    from rfe_pyro.data.validation import DataError
    from rfe_pyro.inference.runs import CheckpointError
    from rfe_pyro.physics.tir import TirError

    return CLIError, TirError, DataError, CheckpointError, OutputError


def _resume_hint(args: argparse.Namespace) -> str:
    from rfe_pyro.inference.workflow import checkpoint_dir

    run = getattr(args, "resume", None) or getattr(args, "out", None)
    if args.command != "train" or run is None:
        return ""
    if not (checkpoint_dir(run) / "checkpoint.pt").is_file():
        return " (no checkpoint was reached yet)"
    return f" (continue with: rfe train --resume {run})"


#: per command, the sizes that an allocation too large for the machine comes from
_SIZES = {"train": "--hidden, --guide-hidden, --batch-size, --particles, a part's components "
                   "or bins",
          "reference": "--points, --chains, --draws, --sbc-replicates",
          "estimate": "--chunk-rows", "fusion-fit": "--max-rows", "evaluate": "--max-rows",
          "demo": "--max-rows"}


def _out_of_memory(exc: BaseException, command: str) -> str | None:
    """The line for an allocation this machine could not make (torch's "can't allocate
    memory", Python's MemoryError): the sizes given to ``command``, too large for it; None
    for another error."""
    import re

    text = str(exc)
    if not isinstance(exc, MemoryError) and not (
            isinstance(exc, RuntimeError) and ("can't allocate memory" in text
                                               or "out of memory" in text)):
        return None
    m = re.search(r"allocate (\d+) bytes", text)
    size = f" (one allocation of {int(m.group(1)) / 1e9:.1f} GB)" if m else ""
    flags = _SIZES.get(command)
    return (f"not enough memory{size}: what was asked is too large for this machine; give "
            f"smaller sizes{f' ({flags})' if flags else ''}")


def _run(args: argparse.Namespace) -> None:
    if args.command == "tire" and args.tir is None:
        from rfe_pyro.physics.tir import default_tire_path

        args.tir = default_tire_path()
    args.func(args)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; a user's mistake prints one line and returns 2, a diverged fit 1,
    Ctrl-C 130, SIGTERM 143 (both leaving every output as it was); tracebacks only with
    ``--debug``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_in(argv)).parse_args(argv)
    from rfe_pyro.inference.train_config import TrainingError

    try:
        with _sigterm_stops():
            _run(args)
    except _user_errors() as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except TrainingError as exc:
        if args.debug:
            raise
        print(f"error: {exc}; nothing was written", file=sys.stderr)
        return 1
    except StepFailed as exc:  # the step printed its own error; the demo left nothing
        print(f"error: {exc}; nothing was written", file=sys.stderr)
        return exc.code
    except BrokenPipeError:
        # the reader of stdout left (`rfe ... | head`): the outputs are complete; stop quietly
        # and keep Python's exit flush from raising on the closed pipe (the docs' recipe)
        import os

        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (AttributeError, OSError, ValueError):
            pass
        return EXIT_PIPE
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        how = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
        print(f"{how}: rfe {args.command} stopped; nothing was replaced"
              + _resume_hint(args), file=sys.stderr)
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPT
    except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback with --debug
        if args.debug:
            raise
        if (said := _out_of_memory(exc, args.command)) is not None:  # sizes a user gave, not a bug
            print(f"error: {said}; nothing was replaced", file=sys.stderr)
            return EXIT_USAGE
        print(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the "
              "traceback, and please report it)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
