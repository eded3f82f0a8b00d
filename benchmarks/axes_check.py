"""The axes check (`rfe_pyro.data.validation.check_signs`) on simulated logs, both ways: on
each dataset's splits, per wheel and single road, the share of rows beyond 0.02 of slip
whose force has ISO-W's sign (Fx with kappa, Fy against alpha), as the logs are and with the
slip negated (a log in axes of the other sign); and how often the check refuses each.

Run: .venv/bin/python benchmarks/axes_check.py DATA [DATA ...]
        [--results docs/results.md --section "axes check"]

DATA: dataset folders of `rfe simulate` (e.g. the small scale with both friction modes, the
second tire of benchmarks/second_tire.py and `--scenario trailer`). A single road is one
run's rows of one friction value (`run_id`, `mu`); a group needs the check's 50 rows beyond
the slip to be judged, as in the check itself.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from _page import add_page_arguments, check_page, write_page  # the helper beside this script

from rfe_pyro.data.validation import (
    FORCE_SIGNS,
    SIGN_AGREE_MIN,
    DataError,
    check_signs,
    sign_agreement,
)


def _refused(df: pd.DataFrame) -> bool:
    try:
        check_signs(df, "log")
    except DataError:
        return True
    return False


def _shares(groups: list[pd.DataFrame], slip: str, force: str, sign: float) -> np.ndarray:
    """Each judged group's share of rows beyond the slip with the convention's sign."""
    got = [sign_agreement(g[slip].to_numpy(np.float64), g[force].to_numpy(np.float64), sign)
           for g in groups]
    return np.array([a for a, _ in filter(None, got)])


def rows_for(folder: Path) -> list[str]:
    """One table row per split and slip of the dataset in ``folder``."""
    lines = []
    for split in ("train", "test"):
        df = pd.read_parquet(folder / f"{split}.parquet")
        roads = [g for _, g in df.groupby(["run_id", "mu"])]
        wheels = [w for r in roads for _, w in r.groupby("wheel")]
        for slip, (force, sign) in FORCE_SIGNS.items():
            flip = {slip: -df[slip]}
            kept, flipped = (_shares(wheels, slip, force, sign),
                             _shares(wheels, slip, force, -sign))
            refused_kept = np.mean([_refused(r) for r in roads])
            refused_flipped = np.mean([_refused(r.assign(**{slip: -r[slip]})) for r in roads])
            lines.append(
                f"| {folder.name} | {split} | {slip} | {len(kept)} | {100 * kept.min():.1f} / "
                f"{100 * np.median(kept):.1f} | {100 * flipped.max():.1f} | "
                f"{'refused' if _refused(df) else 'passes'} / "
                f"{'refused' if _refused(df.assign(**flip)) else 'passes'} | "
                f"{100 * refused_kept:.0f} / {100 * refused_flipped:.0f} % of {len(roads)} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, nargs="+", help="dataset folders of rfe simulate")
    add_page_arguments(ap, "axes check")
    args = ap.parse_args()
    check_page(args)
    lines = ["| dataset | split | slip | wheel-roads judged | share with ISO-W's sign, min / "
             "median (%) | negated, max (%) | whole split: as is / negated | single roads "
             "refused: as is / negated |", "|---|---|---|---|---|---|---|---|"]
    for folder in args.data:
        lines += rows_for(folder)
    print("\n".join(lines))
    about = (f": the check refuses a wheel's rows where fewer than {SIGN_AGREE_MIN:.0%} of "
             "those beyond 0.02 of slip have the convention's sign, so every judged wheel of "
             "every single road passes as simulated and fails negated where the column's "
             "min sits above and its max below that share.")
    write_page(args, "The axes check on simulated logs", about, lines)


if __name__ == "__main__":
    main()
