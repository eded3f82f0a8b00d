"""rfe train's default recipe on a second tire at small scale: does what was tuned on the
shipped tire carry over? Its hybrid decoder starts from the dataset's own tire file, as a
user's would from theirs (`--tire`).

Run: .venv/bin/python benchmarks/second_tire.py [--tire MY.tir] [--seeds 0 1]
        [--work runs/second_tire] [--results docs/results.md --section "second tire"]

Without --tire it writes a variant of the shipped MF 6.1 tire (the project has one measured
tire file): a softer, rounder, more load-sensitive tire, each change named in VARIANT below,
so that slip stiffness, peak shape and load dependence all differ from what the defaults
were chosen on. It simulates the small dataset (the demo's maneuvers, discrete friction,
seed 0) once with the shipped tire and once with the second on front and rear axles, then
trains and scores the configurations on both with benchmarks/study.py (each oracle uses its
dataset's own tire, copied into the dataset).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

from _page import add_page_arguments, check_page  # the helper beside this script

from rfe_pyro.physics.tir import default_tire_path, read_tir

#: parameter -> value in the variant (the shipped tire's value in the comment)
VARIANT = {
    "PKX1": 22.0,      # 32.91: longitudinal slip stiffness Kx/Fz, 33 % softer
    "PKY1": -19.0,     # -28.32: cornering stiffness Ky/Fznom, 33 % softer
    "PCX1": 1.35,      # 1.548: a rounder longitudinal peak
    "PCY1": 1.30,      # 1.476: a rounder lateral peak
    "PDX2": -0.18,     # -0.112: friction falls faster with load
    "PDY2": -0.20,     # -0.132
    "PEX1": -0.30,     # 0.27: curvature, a sharper fall after the peak
    "PEY1": -0.80,     # -0.347
}

RFE = [sys.executable, "-m", "rfe_pyro.cli"]
HERE = Path(__file__).parent


def write_variant(out: Path) -> Path:
    """Write the shipped tire with VARIANT's values; checked by reading it back."""
    text = default_tire_path().read_text()
    for name, value in VARIANT.items():
        text, n = re.subn(rf"^({name}\s*=\s*)\S+", rf"\g<1>{value}", text, flags=re.M)
        if n != 1:
            raise RuntimeError(f"{name}: found {n} times in the shipped tire")
    if out.is_file():  # written by an earlier call; never replace someone else's file
        if out.read_text() != text:
            raise SystemExit(f"{out}: exists and is not this script's variant; give --tire "
                             "or another --work")
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text)
    read_tir(tmp)  # refuse a file the reader would not take
    tmp.replace(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tire", type=Path, help="a .tir file (default: the variant)")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--work", type=Path, default=Path("runs/second_tire"))
    ap.add_argument("--configs", nargs="+", default=["the posterior recipe, the data's own "
                                                     "tire file"])
    add_page_arguments(ap, "second tire")
    args = ap.parse_args()
    check_page(args)
    tire = args.tire or write_variant(args.work / "variant.tir")
    datasets = [args.work / "shipped", args.work / "second"]
    for data, path in zip(datasets, [default_tire_path(), tire], strict=True):
        if not (data / "meta.json").is_file():
            subprocess.run([*RFE, "simulate", "--out", str(data), "--scale", "small",
                            "--tire", str(path), "--seed", "0", "--no-figures", "--quiet"],
                           check=True)
    page = ["--results", str(args.results), "--section", args.section] if args.results else []
    subprocess.run([sys.executable, str(HERE / "study.py"), "--data", *map(str, datasets),
                    "--work", str(args.work / "runs"), "--seeds", *map(str, args.seeds),
                    "--configs", *args.configs, *page, *(["--force"] if args.force else [])],
                   check=True)


if __name__ == "__main__":
    main()
