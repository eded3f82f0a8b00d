"""Every option of `rfe`'s commands set to odd values, one at a time: what a user's typo or a
script's bad variable gives. Each command runs in this process (`rfe_pyro.cli.main`) from a
base invocation that works, with one option replaced; the script prints the findings:

- ``INTERNAL``: an internal error or a traceback (a bug: a user's mistake gets one line);
- ``MULTILINE``: a refusal (exit 2) of more than one line;
- ``WROTE``: a refusal that left a file behind;
- ``CODE``: an exit code other than 0, 2 or a diverged fit's 1;
- ``accepted``: an odd value (NaN, infinity, -1, 1e9, "", a word) taken without a word, to
  read by eye (-1 or 1e9 can be meant).

Stop 57 found its refusals of 11 lines, NaN taken as a setting, a filter walk wider than its
grid, seeds and SBC counts ending in internal errors with it; on the code after, its only
findings are values a user can mean (a drift of 1e9, an empty column map, a summary named
"abc"). Each value runs under a time limit (a valid but long value is skipped, not judged).

Run: .venv/bin/python benchmarks/odd_options.py RUN LOG [COMMAND ...]
        [--limit SECONDS] [--values V ...]

RUN: a run folder (`rfe demo`'s runs/demo/run); LOG: a log with mu of its kind (a few
thousand rows keep it quick); COMMAND: estimate, fusion-fit, export, evaluate, tire,
reference, simulate, train (default: the first five). Outputs go to a temporary folder and
the commands run with it as the working directory, so a value read as a file name (a
`--summary` named "-1") lands there.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import tempfile
from pathlib import Path

VALUES = ("0", "-1", "nan", "inf", "1e9", "", "abc", "/nonexistent/x", "-0.5", "2.5", "1,2",
          "x=1")
#: odd values whose acceptance is printed to read by eye
_SAID = ("nan", "inf", "-1", "1e9", "-0.5", "abc", "")
#: options whose values are not numbers or are switches
_SKIP = {"--quiet", "--debug", "--force", "--no-oracle", "--no-figures", "--flag-beyond"}


class _Slow(BaseException):
    """A value that runs past the limit: skipped, not judged."""


def _alarm(*_) -> None:
    raise _Slow


def bases(run: Path, log: Path, out: Path) -> dict[str, list[str]]:
    """A working invocation per command, its outputs under ``out``."""
    data = run.parent / "data"
    return {
        "estimate": ["estimate", str(run), "--data", str(log), "--out", str(out / "o.csv"),
                     "--quiet"],
        "fusion-fit": ["fusion-fit", str(run), "--data", str(log), "--out",
                       str(out / "f.json"), "--quiet"],
        "export": ["export", str(run), "--out", str(out / "e.pt"), "--quiet"],
        "evaluate": ["evaluate", str(run), "--out", str(out / "ev"), "--max-rows", "200",
                     "--no-oracle", "--quiet"],
        "tire": ["tire", "--plot", str(out / "t.png")],
        "reference": ["reference", str(run), "--out", str(out / "rf"), "--points", "4",
                      "--warmup", "20", "--draws", "20", "--sbc-replicates", "10", "--quiet"],
        "simulate": ["simulate", "--out", str(out / "sim"), "--scale", "small", "--no-figures",
                     "--quiet"],
        "train": ["train", str(data), "--out", str(out / "tr"), "--steps", "2",
                  "--guide-steps", "2", "--no-baseline", "--quiet"],
    }


def run_once(argv: list[str], out: Path, limit: int) -> tuple[object, str, list[str]]:
    """(exit code or "slow", stderr, the files left under ``out``) of one invocation."""
    import shutil

    from rfe_pyro.cli import main

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    err = io.StringIO()
    signal.alarm(limit)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code
    except _Slow:
        code = "slow"
    finally:
        signal.alarm(0)
    return code, err.getvalue(), [str(p.relative_to(out)) for p in out.rglob("*")]


def judge(code: object, err: str, wrote: list[str]) -> str | None:
    """The finding of one invocation, or None."""
    lines = [ln for ln in err.splitlines()
             if ln.strip() and not ln.startswith(("note:", "warning:"))]
    if "internal error" in err or "Traceback" in err:
        return "INTERNAL"
    if code == 2 and len(lines) != 1:
        return f"MULTILINE({len(lines)})"
    if code == 2 and wrote:
        return f"WROTE {wrote[:3]}"
    if code not in (0, 1, 2, "slow"):
        return f"CODE {code}"
    return None


def options(command: str) -> list[str]:
    """The options of ``command`` that take a value."""
    from rfe_pyro.cli import build_parser

    parser = build_parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [a.option_strings[-1] for a in sub.choices[command]._actions
            if a.option_strings and a.nargs != 0 and a.option_strings[-1] not in _SKIP]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("log", type=Path)
    ap.add_argument("commands", nargs="*",
                    default=["estimate", "fusion-fit", "export", "evaluate", "tire"])
    ap.add_argument("--limit", type=int, default=40, help="seconds per invocation")
    ap.add_argument("--values", nargs="+", default=list(VALUES))
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    run, log = args.run.resolve(), args.log.resolve()
    signal.signal(signal.SIGALRM, _alarm)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        os.chdir(tmp)
        base = bases(run, log, out)
        findings = 0
        for command in args.commands:
            code, err, _ = run_once(base[command], out, 4 * args.limit)
            print(f"== {command}: the base invocation exits {code}")
            for opt in options(command):
                for value in args.values:
                    argv = list(base[command])
                    if opt in argv:
                        argv[argv.index(opt) + 1] = value
                    else:
                        argv += [opt, value]
                    code, err, wrote = run_once(argv, out, args.limit)
                    if (found := judge(code, err, wrote)) is not None:
                        findings += 1
                        print(f"{found}: {command} {opt} {value!r}: {err.strip()[-300:]!r}")
                    elif code == 0 and value in _SAID:
                        print(f"accepted: {command} {opt} {value!r}")
        print(f"{findings} finding(s)")


if __name__ == "__main__":
    main()
