"""`rfe train`'s two phases (the tire model's fit, the guide's refit) timed on one dataset, for
this checkout and, with ``--against REV``, for another commit on the same data, and whether
the two trained the same bytes (model, guide, baseline and history.json but its seconds and
the refit's process count). ``--workers 1 2`` trains this checkout once per count of
processes (``rfe train --workers``: with ``--guide-start both`` two starts side by side, and
with more than one the L2 baseline beside the fit), the first count's run the one the others
are compared with. Each row gives both phases, the L2 baseline's own seconds (and whether it
trained beside the fit) and the command's wall time.

A speed-up that keeps a run's bytes keeps every figure measured with it; one that does not
needs them measured anew. Run it on an idle machine (one thread per phase, as `rfe train`):

    .venv/bin/python benchmarks/bench_train.py --data runs/demo/data --against HEAD~1
    .venv/bin/python benchmarks/bench_train.py --data runs/study/cont --steps 300 \\
        --guide-steps 300 --guide-start both --against 8a1199a
    .venv/bin/python benchmarks/bench_train.py --guide-start both --workers 1 2

(the small-scale demo data are simulated into --data first when absent, not timed).
"""

from __future__ import annotations

import argparse
import filecmp
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rfe_pyro.cli.demo import DEMO_GUIDE_START, DEMO_STEPS
from rfe_pyro.inference.runs import without_timing

ROOT = Path(__file__).resolve().parent.parent
COMPARED = ("model.pt", "guide.pt", "baseline.pt")


def train(code: Path, data: Path, out: Path, args: list[str]) -> dict:
    """`rfe train` with the code in ``code`` (its own checkout first on the path); returns
    the history, with the command's wall time (imports, the L2 baseline and the writing
    included) as ``command_seconds``."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "rfe_pyro.cli", "train", str(data), "--out",
                        str(out), "--quiet", *args], cwd=code, stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:  # its warnings (short budgets) are not the figures; its errors are
        raise SystemExit(f"rfe train with {code} failed ({p.returncode}):\n{p.stderr}")
    return {**json.loads((out / "history.json").read_text()),
            "command_seconds": time.perf_counter() - t0}


def phases(h: dict) -> tuple[float, float, int, int]:
    """(first-phase s, refit s, first-phase steps, refit steps) from a history."""
    refit = h.get("guide_fit") or {}
    starts = refit.get("starts") or [refit]
    refit_steps = sum(st.get("steps_run", 0) for st in starts) if refit else 0
    return (h["seconds"] - refit.get("seconds", 0.0), refit.get("seconds", 0.0),
            h["steps_run"], refit_steps)


def same_bytes(a: Path, b: Path) -> list[str]:
    """The compared files that differ between two runs (history.json without its seconds and
    process count)."""
    differ = [f for f in COMPARED if (a / f).is_file() != (b / f).is_file()
              or ((a / f).is_file() and not filecmp.cmp(a / f, b / f, shallow=False))]
    ha, hb = (without_timing(json.loads((r / "history.json").read_text())) for r in (a, b))
    return differ + ([] if ha == hb else ["history.json"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("runs/demo/data"))
    ap.add_argument("--steps", type=int, default=DEMO_STEPS["small"][0],
                    help="first phase (default rfe demo's)")
    ap.add_argument("--guide-steps", type=int, default=DEMO_STEPS["small"][1],
                    help="refit (default rfe demo's)")
    ap.add_argument("--guide-start", default=DEMO_GUIDE_START, help="(default rfe demo's)")
    ap.add_argument("--against", metavar="REV", help="also train with this commit's code")
    ap.add_argument("--workers", type=int, nargs="+", default=[1], metavar="N",
                    help="train this checkout with each of these `rfe train --workers`")
    args = ap.parse_args()
    if not (args.data / "meta.json").is_file():
        subprocess.run([sys.executable, "-m", "rfe_pyro.cli", "simulate", "--out",
                        str(args.data), "--scale", "small", "--seed", "0", "--quiet"],
                       check=True, stdout=subprocess.DEVNULL)
    targs = ["--steps", str(args.steps), "--guide-steps", str(args.guide_steps),
             "--guide-start", args.guide_start, "--seed", "0"]
    data = args.data.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # (label, code, extra arguments): this checkout once per process count
        trains = [(f"here, {n} proc", ROOT, ["--workers", str(n)]) for n in args.workers]
        if args.against:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q",
                            str(tmp / "code"), args.against], check=True)
            trains.append((args.against, tmp / "code", []))
        try:
            runs = {}
            print(f"rfe train {data} {' '.join(targs)}")
            print(f"{'code':>14} {'fit s':>7} {'steps/s':>8} {'refit s':>8} {'steps/s':>8} "
                  f"{'L2 s':>6} {'beside':>6} {'command s':>9}")
            for name, code, extra in trains:
                runs[name] = tmp / f"run-{len(runs)}"
                h = train(code, data, runs[name], targs + extra)
                fs, rs, fn, rn = phases(h)
                base = h.get("baseline") or {}
                print(f"{name:>14} {fs:7.1f} {fn / fs:8.1f} {rs:8.1f} "
                      f"{(rn / rs if rs else float('nan')):8.1f} "
                      f"{base.get('seconds', float('nan')):6.1f} "
                      f"{('yes' if base.get('beside') else 'no'):>6} "
                      f"{h['command_seconds']:9.1f}")
            first, *others = runs
            for name in others:
                differ = same_bytes(runs[first], runs[name])
                print(f"{name} against {first}: "
                      + ("the same bytes" if not differ else f"bytes differ: {', '.join(differ)}"))
        finally:
            if args.against:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(tmp / "code")], check=False)


if __name__ == "__main__":
    main()
