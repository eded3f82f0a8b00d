"""Where PSIS k-hat > 0.7 comes from: the share of flagged rows against the number of draws,
and how much the flagged rows' importance weights actually vary.

k-hat is the shape of the importance weights' upper tail (Vehtari et al. 2024) and does not
see the tail's mass: a guide whose log density ratio to the exact posterior rises by one nat
at its 0.1 % quantile is flagged although importance sampling from it barely moves. This
script measures, on the rows ``rfe reference`` and the study use (same selection, q drawn
through its own icdf), per run and number of draws S: the share of rows with k-hat > 0.7,
the flagged rows' median effective sample size over S and median largest normalized weight
(S * max w / sum w; 1 for a perfect guide) and their mean KL(q || exact), against the other
rows'. A share that grows with S is a real tail mismatch; a flagged row whose weights stay
within a few times their mean is one that does not matter for any read-out.

``--optimum-steps N`` also scores the guide's own family fitted to each row's exact
posterior alone (its raw outputs per row, N Adam steps of the refit's objective from the
amortized guide's): a q with no amortization error, whose k-hat share says whether fitting
better clears the flags.

``--student-t EPS,NU,SCALE`` (repeatable) also scores each q mixed with a heavier tail,
(1 - EPS) q + EPS Student-t(NU) at q's mean with SCALE times q's sd: how far a defensive
component lowers the k-hat share, and what it costs in KL(q || exact).

``--calibration`` scores k-hat itself on importance weights of known shape instead, 200
replicates of S = 2,000 each (the rows and draws of a run): bounded weights (whose true
tail shape is below 0, so that importance sampling has finite variance), bounded weights
with a dent (a small share of draws where p is a few times q: the pattern of the flagged
rows' largest weights) and Pareto tails of known shape.

Run:
    .venv/bin/python benchmarks/khat_tails.py runs/study/cont/<run>-s0 runs/study/cont/<run>-s1
    .venv/bin/python benchmarks/khat_tails.py RUN --draws 2000 --optimum-steps 1000
    .venv/bin/python benchmarks/khat_tails.py --calibration
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
from _page import add_page_arguments, check_page, write_page  # the helper beside this script
from scipy import special


def per_row_optimum(guide, sub, exact, steps: int, lr: float = 0.01):
    """The guide's own family fitted to each row's exact posterior separately: its raw
    outputs per row, started at the amortized guide's, by the refit's objective (the KL both
    ways), on every 4th point of the quadrature grid. What k-hat gives a q of that family
    with no amortization error."""
    if not (hasattr(guide, "raw") and hasattr(guide, "family")):
        raise SystemExit("--optimum-steps: the run's guide has no raw outputs and family "
                         "(an amortized encoder guide has)")
    grid = torch.as_tensor(exact.grid[::4])
    dx = float(grid[1] - grid[0])
    p = torch.as_tensor(exact.density[:, ::4], dtype=torch.float64)
    p = p / (p.sum(1, keepdim=True) * dx)
    log_p = torch.log(p.clamp_min(1e-300))
    with torch.no_grad():
        out = torch.nn.Parameter(guide.raw(sub.inputs, sub.obs).double())
    opt = torch.optim.Adam([out], lr=lr)
    at = grid[:, None].expand(-1, len(sub))
    for _ in range(steps):
        log_q = guide.family(out).log_prob(at).T  # (N, G)
        forward = (p * (log_p - log_q)).sum(1) * dx
        reverse = (torch.exp(log_q) * (log_q - log_p)).sum(1) * dx
        opt.zero_grad()
        (forward + reverse).sum().backward()
        opt.step()
    with torch.no_grad():
        return guide.family(out.detach().to(sub.inputs.dtype))


def tails(run_dir: Path, draws: list[int], points: int, seed: int,
          optimum_steps: int = 0, student_t: list[tuple[float, float, float]] = ()
          ) -> list[dict]:
    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.references.compare import _icdf_draws, _log_q_grid
    from rfe_pyro.references.nuts import quadrature_posterior, select_rows

    run = load_run(run_dir)
    run.model.eval()
    run.guide.eval()
    data = TireData.from_frame(run_data(run).test, tuple(run.config["model"]["observe"]))
    sub = data.subset(select_rows(data, min(points, len(data)), seed))
    exact = quadrature_posterior(run.model, sub)
    with torch.no_grad():
        qs = {"amortized": run.guide.posterior(sub.inputs, sub.obs)}
    if optimum_steps:
        qs["per-row optimum"] = per_row_optimum(run.guide, sub, exact, optimum_steps)
    name = f"{run_dir.parent.name}/{run_dir.name}"
    out = []
    for label, q in qs.items():
        out += _scores(run.model, lambda n, q=q: _icdf_draws(q, n, len(sub), seed),
                       q.log_prob, _log_q_grid(q, exact.grid), sub, exact, draws, name, label)
        for eps, nu, scale in student_t:
            t = _StudentTMix(q, eps, nu, scale, seed)
            out += _scores(run.model, lambda n, t=t: t.draw(n, len(sub)), t.log_prob,
                           t.log_prob(torch.as_tensor(exact.grid)[:, None].expand(
                               -1, len(sub))).T.double().numpy(), sub, exact, draws, name,
                           f"{label} + {eps:g} x Student-t({nu:g}), {scale:g} x its sd")
    return out


class _StudentTMix:
    """q' = (1 - eps) q + eps t_nu(q's mean, scale x q's sd): q with a heavier tail mixed in,
    the way a defensive component would be (draws of q through its icdf, as elsewhere)."""

    def __init__(self, q, eps: float, nu: float, scale: float, seed: int) -> None:
        import torch.distributions as dist

        self.q, self.eps, self.seed = q, eps, seed
        with torch.no_grad():  # the t's own scale for an sd of scale x q's sd (nu > 2)
            self.t = dist.StudentT(nu, q.mean, scale * q.stddev * math.sqrt((nu - 2) / nu))

    def draw(self, n: int, rows: int) -> torch.Tensor:
        from rfe_pyro.references.compare import _icdf_draws

        gen = torch.Generator().manual_seed(self.seed + 1)
        # torch's Student-t takes no generator: seed its draws without touching the caller's
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(self.seed + 2)
            heavy = self.t.sample((n,))
            pick = torch.rand((n, rows), generator=gen) < self.eps
            return torch.where(pick, heavy, _icdf_draws(self.q, n, rows, self.seed))

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.q.mean.dtype)
        with torch.no_grad():
            return torch.logaddexp(self.q.log_prob(x) + math.log1p(-self.eps),
                                   self.t.log_prob(x) + math.log(self.eps))


def _scores(model, draw, log_prob, log_q_grid: np.ndarray, sub, exact, draws: list[int],
            name: str, label: str) -> list[dict]:
    """k-hat and the weights' figures for draws of one q (``draw(S)`` (S, N), its
    ``log_prob`` and its log density on the quadrature grid)."""
    from rfe_pyro.references.diagnostics import kl_q_p_grid, run_psis

    kl = kl_q_p_grid(log_q_grid, exact.grid, exact.density.astype(np.float64))
    out = []
    for s in draws:
        mu = draw(s)
        with torch.no_grad():
            lj = model.log_joint(mu, sub.inputs, sub.obs).double().numpy()
            lq = log_prob(mu).double().numpy()
        with np.errstate(over="ignore"):  # arviz's GPD fit overflows harmlessly at large S
            k = run_psis(lj, lq, mu.double().numpy()).khat
        lw = lj - lq
        w = np.exp(lw - special.logsumexp(lw, axis=0, keepdims=True))  # (S, N), columns sum 1
        ess = 1.0 / (w**2).sum(0) / s
        flagged = k > 0.7
        out.append({"run": name, "q": label, "draws": s, "kl": float(kl.mean()),
                    "share": float(flagged.mean()),
                    "ess": float(np.median(ess[flagged])) if flagged.any() else float("nan"),
                    "max_w": float(np.median(s * w.max(0)[flagged])) if flagged.any()
                    else float("nan"),
                    "peak": float(np.median((lw.max(0) - np.median(lw, 0))[flagged]))
                    if flagged.any() else float("nan"),
                    "kl_flagged": float(kl[flagged].mean()) if flagged.any() else float("nan"),
                    "kl_other": float(kl[~flagged].mean())})
    return out


def _cases(rng: np.random.Generator, reps: int, s: int) -> list[tuple[str, str, np.ndarray]]:
    """(case, true tail shape, log weights (reps, s)): the true shape of bounded weights
    is below 0 (finite moments of every order)."""
    def dent(share: float, height: float) -> np.ndarray:
        lw = 0.05 * rng.standard_normal((reps, s))
        lw[:, : int(share * s)] += height
        return lw

    return [
        ("smooth, nearly flat: log w ~ N(0, 0.05²)", "0 (log-normal)",
         0.05 * rng.standard_normal((reps, s))),
        ("bounded: log w ~ U(0, 0.3)", "< 0", 0.3 * rng.random((reps, s))),
        ("a dent: 1 % of draws 1.2 nats up, the rest as the first", "< 0 (bounded)",
         dent(0.01, 1.2)),
        ("a dent: 3 % of draws 0.5 nats up", "< 0 (bounded)", dent(0.03, 0.5)),
        ("a dent: 0.5 % of draws 0.7 nats up", "< 0 (bounded)", dent(0.005, 0.7)),
        ("Pareto tail: w = U^-0.5", "0.5", -0.5 * np.log(rng.random((reps, s)))),
        ("Pareto tail: w = U^-0.9", "0.9", -0.9 * np.log(rng.random((reps, s)))),
    ]


def calibration(reps: int = 200, s: int = 2000, seed: int = 0) -> list[str]:
    """k-hat on weights of known shape: its median, the share above 0.7, and the ESS / S and
    S max w that say how much the weights vary."""
    import arviz as az

    lines = ["| weights (S = 2,000, 200 replicates) | true tail shape | median k̂ | "
             "k̂ > 0.7 % | median ESS / S | median S max w |", "|---|---|---|---|---|---|"]
    for name, true, lw in _cases(np.random.default_rng(seed), reps, s):
        with np.errstate(over="ignore"):
            _, k = az.psislw(lw.copy())
        w = np.exp(lw - special.logsumexp(lw, axis=1, keepdims=True))
        ess = 1.0 / (w**2).sum(1) / s
        lines.append(f"| {name} | {true} | {np.median(k):.2f} | {100 * np.mean(k > 0.7):.1f} "
                     f"| {np.median(ess):.3f} | {np.median(s * w.max(1)):.1f} |")
    return lines


def _t_spec(text: str) -> tuple[float, float, float]:
    try:
        eps, nu, scale = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give EPS,NU,SCALE, e.g. 0.05,5,2") from None
    if not (0 < eps < 1 and nu > 2 and scale > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: needs 0 < EPS < 1, NU > 2, SCALE > 0")
    return eps, nu, scale


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path)
    ap.add_argument("--optimum-steps", type=int, default=0, metavar="N",
                    help="also score the guide's family fitted to each row's exact "
                         "posterior alone (N Adam steps; 0: not)")
    ap.add_argument("--student-t", action="append", default=[], type=_t_spec,
                    metavar="EPS,NU,SCALE",
                    help="also score each q mixed with a Student-t component: weight EPS "
                         "in (0, 1), NU > 2 degrees of freedom, SCALE times q's sd "
                         "(repeatable)")
    ap.add_argument("--calibration", action="store_true",
                    help="score k-hat on weights of known shape instead of runs")
    ap.add_argument("--draws", nargs="+", type=int, default=[2000, 8000, 32000])
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    add_page_arguments(ap, "k-hat tails")
    args = ap.parse_args()
    if args.calibration == bool(args.runs):
        ap.error("give run folders, or --calibration alone")
    if args.calibration and args.section == "k-hat tails":
        args.section = "k-hat calibration"
    check_page(args)
    if args.calibration:
        lines = calibration(seed=args.seed)
        print("\n".join(lines))
        write_page(args, "What k̂ > 0.7 means on weights of known shape", "; see the "
                   "script's docstring. Bounded weights have finite variance for every S.",
                   lines)
        return
    if min(args.draws) < 100 or args.points < 1 or args.optimum_steps < 0:
        ap.error("--draws must be >= 100 (PSIS fits the largest 3 sqrt(S) weights), "
                 "--points >= 1 and --optimum-steps >= 0")
    torch.set_num_threads(1)  # per-row work on tiny networks: one thread is fastest
    rows = [r for run in args.runs
            for r in tails(run, args.draws, args.points, args.seed, args.optimum_steps,
                           args.student_t)]
    lines = ["| run | q | draws S | mean KL(q‖exact) | k̂ > 0.7 % | flagged rows: median "
             "ESS / S | median S max w | median log(max w / median w) | mean KL(q‖exact) | "
             "other rows: mean KL |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['run']} | {r['q']} | {r['draws']} | {r['kl']:.4f} | "
              f"{100 * r['share']:.1f} | {r['ess']:.3f} | {r['max_w']:.1f} | {r['peak']:.2f} "
              f"| {r['kl_flagged']:.4f} | {r['kl_other']:.4f} |" for r in rows]
    print("\n".join(lines))
    write_page(args, "Where k̂ > 0.7 comes from", f" on {args.points} test rows per run (the "
               "reference rows); see the script's docstring. k̂ is the shape of the weights' "
               "upper tail, not its mass.", lines)


if __name__ == "__main__":
    main()
