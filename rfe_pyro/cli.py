"""The ``rfe`` command line. The only module of rfe_pyro that may import concrete models
and guides; each subcommand turns its arguments into a config and calls library code."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """An error to print as one line, without a traceback."""


def _cmd_tire(args: argparse.Namespace) -> None:
    import pandas as pd

    from .tir import read_tir
    from .tire_table import evaluate_table
    from .validation import atomic_path

    tire = read_tir(args.tir)
    if args.inputs is None and args.plot is None:
        raise CLIError("rfe tire: give --inputs IN.csv --out OUT.csv, or --plot OUT.png")
    if args.inputs is not None:
        if args.out is None:
            raise CLIError("rfe tire: --inputs needs --out OUT.csv")
        try:
            df = pd.read_csv(args.inputs)
        except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise CLIError(f"{args.inputs}: cannot read CSV: {exc}") from None
        res = evaluate_table(tire, df, source=str(args.inputs))
        with atomic_path(args.out) as tmp:
            res.to_csv(tmp, index=False, float_format="%.17g")
        print(f"wrote {len(res)} rows to {args.out}")
    if args.plot is not None:
        from .plots import plot_tire_curves

        fig = plot_tire_curves(tire)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, dpi=110, format=Path(args.plot).suffix.lstrip(".") or "png")
        print(f"wrote {args.plot}")


def build_parser() -> argparse.ArgumentParser:
    from .tir import default_tire_path

    p = argparse.ArgumentParser(prog="rfe", description="Road friction estimation on Pyro.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("tire", help="evaluate a Magic Formula .tir file on a table, or plot it",
                       description="Evaluate MF 6.1 (MFeval useMode 111) on a CSV of tire "
                       "states, or draw its classic curves.")
    t.add_argument("tir", nargs="?", type=Path, default=default_tire_path(),
                   help="tire property file (default: the shipped MF 6.1 sample tire)")
    t.add_argument("--inputs", type=Path, help="CSV with Fz_N,kappa,alpha_rad,gamma_rad,Vx_mps"
                   " and optional LMUX,LMUY (default 1)")
    t.add_argument("--out", type=Path, help="output CSV: the inputs plus Fx_N,Fy_N,Mz_Nm,mux,muy")
    t.add_argument("--plot", type=Path, help="write the tire-curve figure (PNG) here")
    t.set_defaults(func=_cmd_tire)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from .tir import TirError
    from .validation import DataError

    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (CLIError, TirError, DataError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
