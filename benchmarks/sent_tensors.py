"""What happens to a tensor the caller reads while a spawned pool sends it: sent as it is (the
pool's own pickling moves its storage into shared memory in place, in the pool's feeder
thread) or as bytes (``rfe_pyro.processes.to_bytes``, copied before ``submit`` returns).

Each run is a process of its own (a read of freed memory may kill it): it sends 200 times a
list of 20 tensors of 160,000 float64 values and, while each is on its way, sums them again
and again, counting the sums that differ from the sums before sending. Printed per run: its
exit (0, or -11 for a segmentation fault) and the wrong sums. Stop 62 measured, on the 2-core
VM beside two busy processes (as under pytest-xdist's two workers, where CI failed): as
tensors 4 of 4 runs killed by a segmentation fault (a first version of the script: 2 of 4,
and a wrong sum in another), as bytes 4 of 4 whole, no wrong sum; alone, both 4 of 4 whole
(24-29 s a run): the race needs the cores shared.

Run: .venv/bin/python benchmarks/sent_tensors.py [--as tensors|bytes] [--runs N]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time


def nothing(sent: object) -> int:
    """The worker's task: the data arriving is all that is measured."""
    return 0


def child(how: str) -> int:
    """One run: the sums that came out wrong while their tensors were being sent."""
    import torch

    from rfe_pyro.processes import spawn_pool, to_bytes

    torch.set_num_threads(1)
    wrong = 0
    with spawn_pool(1) as pool:
        pool.submit(nothing, 0).result()  # the worker started before the trials
        for _ in range(200):
            xs = [torch.randn(20000, 8, dtype=torch.float64) for _ in range(20)]
            sums = [float(x.sum()) for x in xs]
            job = pool.submit(nothing, to_bytes(xs) if how == "bytes" else xs)
            while not job.done():
                wrong += sum(float(x.sum()) != s for x, s in zip(xs, sums, strict=True))
            job.result()
    return wrong


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--as", dest="how", choices=("tensors", "bytes"), default="tensors")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(child(args.how))
        return
    crashed = wrong = 0
    for k in range(args.runs):
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, __file__, "--as", args.how, "--child"],
                              capture_output=True, text=True, timeout=600)
        sums = done.stdout.strip().splitlines()[-1] if done.returncode == 0 else "-"
        crashed += done.returncode != 0
        wrong += int(sums) if sums != "-" else 0
        print(f"run {k + 1}: exit {done.returncode}, wrong sums {sums} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"as {args.how}: {crashed} of {args.runs} runs ended abnormally, {wrong} wrong sums "
          "in the others")


if __name__ == "__main__":
    main()
