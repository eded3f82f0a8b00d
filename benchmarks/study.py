"""Ablation study: train a grid of configurations on two seeds per dataset, evaluate each
against the oracle and its own model's exact posterior, and write a Markdown table.

Run (paper scale, about an hour on 2 cores; any scale works, the page says which):
    .venv/bin/rfe simulate --out runs/study/cont --mu continuous --seed 5 --no-figures
    .venv/bin/rfe simulate --out runs/study/disc --mu discrete --seed 0 --no-figures
    .venv/bin/python benchmarks/study.py --data runs/study/cont \\
        --results docs/results.md --section "study continuous"
Finished runs under --work are reused, so an interrupted study continues. Each cell is the
mean over seeds with the spread (max - min) in brackets. Columns: MSLL (mean -log q at the
truth), its gap to the noisy-input oracle, CRPS, mean KL(q || exact) and median |mean
difference| / exact sd and median sd ratio on 200 test rows of the run's own model
(quadrature), the share of rows with PSIS k-hat > 0.7, the SBC p-values (median over seeds)
with mu drawn from the model's whole prior and from it restricted to the training labels'
range (q restricted alike; rfe reference's default), mu coverage of central 68/95/99 %
intervals, MAE (and the deterministic L2 baseline's), the refit's held-out objective (its
validation, no test rows; comparable only between rows that refit by the same objective),
`rfe train`'s envelope check (mean KL per draw over the envelope of the training and held-out
rows' states; computed afterwards, with the same split, states and seed, for runs trained
before the check existed), and training seconds (two jobs share the 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from _page import add_page_arguments, check_page, slug  # the helper beside this script

from rfe_pyro.data.validation import write_section

RFE = [sys.executable, "-m", "rfe_pyro.cli"]

#: the tire file's physics learned under the cut from every row's exact label, the mixture
#: guide refitted to it afterwards (how: the rows below)
_HYBRID_CUT = ["--cut", "--labelled-fraction", "1", "--label-sigma", "0.005,0.005",
               "--supervised-weight", "0", "--decoder", "hybrid:slip_noise=0.1",
               "--validate-on", "labelled", "--guide", "mixture:components=3"]
_ON_DRAWS = ["--guide-hidden", "128", "128", "128", "--guide-fit", "simulated"]
#: R5e: the state prior mixed with the population's, the guide refitted at half envelope states
_R5E = [*_HYBRID_CUT, *_ON_DRAWS, "--prior", "state:min_scale=0.08,population_mix=true",
        "--guide-states", "envelope"]
#: R6: R5e with a larger guide fitted afresh (the last flags replace the first)
_R6 = [*_R5E, "--no-warm-start", "--guide", "mixture:components=6", "--guide-hidden",
       "256", "256", "256"]
#: R7, `rfe train`'s default recipe until stop 30: R6 refitted by the KL both ways
_POSTERIOR = [*_R6, "--reverse-kl", "1"]
#: R8, `rfe train`'s default recipe, `posterior`, spelled out: R7 refitted from the guide as
#: built
_R8 = [*_POSTERIOR, "--guide-start", "built"]
#: R9: the refit from both starts (R7's and R8's), keeping the lower held-out objective
_R9 = [*_POSTERIOR, "--guide-start", "both"]

#: configuration name -> `rfe train` arguments over `--recipe paper` (so that each row keeps
#: what it measured when it was written; "{data}" stands for the dataset's folder); the
#: row "the posterior recipe, the refit from the guide as built" is `rfe train`'s default
#: recipe, `posterior` (the rows "... the refit by the KL both ways" and "... the envelope's
#: states" were before it)
CONFIGS = {
    "normal guide (the paper's recipe)": [],
    "paper guide (no label update)": ["--paper-guide"],
    "mixture guide, 3 components": ["--guide", "mixture:components=3"],
    "flow guide, 8 bins": ["--guide", "flow:bins=8"],
    "reweighted wake-sleep, 8 particles": ["--elbo", "rws", "--particles", "8"],
    "no labelled term (supervised weight 0)": ["--supervised-weight", "0"],
    "hybrid decoder (MF from the .tir + MLP)": ["--decoder", "hybrid"],
    "hybrid decoder, no labelled term": ["--decoder", "hybrid", "--supervised-weight", "0"],
    "learned prior p(mu | state)": ["--prior", "state"],
    "learned prior, no labelled term": ["--prior", "state", "--supervised-weight", "0"],
    "learned prior, sd >= 0.1, 16 hidden": ["--prior", "state:min_scale=0.1,hidden=[16]"],
    "Magic Formula decoder + slip noise": ["--decoder", "mf:slip_noise=0.1"],
    "Magic Formula + slip noise, no labelled term": ["--decoder", "mf:slip_noise=0.1",
                                                     "--supervised-weight", "0"],
    "cut feedback, exact labels (sd 0.005), no labelled term": [
        "--cut", "--label-sigma", "0.005,0.005", "--supervised-weight", "0"],
    "cut, exact labels, mixture guide refitted to its model's exact posterior": [
        "--cut", "--label-sigma", "0.005,0.005", "--supervised-weight", "0",
        "--guide", "mixture:components=3", "--guide-fit", "exact"],
    # the decoder learns most from every row's exact label (gap_split: its exact posterior's
    # log loss -0.800 against -0.652 with half the rows), a wider net fits the tire better,
    # and early stopping watches what the model learns from (the labelled objective)
    "cut, every row labelled exactly, 32-128 nets, mixture guide refitted": [
        "--cut", "--labelled-fraction", "1", "--label-sigma", "0.005,0.005",
        "--supervised-weight", "0", "--hidden", "32", "128", "--validate-on", "labelled",
        "--guide", "mixture:components=3", "--guide-fit", "exact"],
    # gap_split on the row above: its exact posterior is 0.23 nats above the oracle's under
    # the same prior, all of it in the MLP decoder's likelihood; the tire file's Magic
    # Formula with the slip noise carried through its slope is what the simulator does
    "cut, every row labelled exactly, hybrid decoder with slip noise, mixture refitted": [
        *_HYBRID_CUT, "--guide-fit", "exact"],
    # the row above's model is the oracle's likelihood (gap_split: within 0.01 nats under
    # the same prior) and its guide the gap: fitted to the recorded rows' exact posteriors it
    # learns the training runs' (F, state) and misses the held-out runs'; fitted on fresh
    # draws from the frozen model (and deeper), it generalizes
    "cut, every row labelled exactly, hybrid decoder with slip noise, mixture refitted on "
    "draws from its model, 128-128-128 guide": [*_HYBRID_CUT, *_ON_DRAWS],
    # gap_split: the fixed N(0.55, 0.3) prior costs the oracle 0.08 nats on these roads;
    # a mixture prior fitted to the training labels (empirical Bayes) gets them back
    "the same with a mixture prior fitted to the labels": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "mixture:components=5", "--paper-guide"],
    # the five free components follow the lumps of 65 training runs' frictions (seed 1's
    # 68 % interval covered 63.7 %) and the discrete levels (58 %); components no narrower
    # than 0.08 cannot
    "the same with a smooth mixture prior (components sd >= 0.08)": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "mixture:components=5,min_scale=0.08",
        "--paper-guide"],
    # the loads carry the accelerations only a high friction allows (the L2 baseline's edge
    # in MAE): a prior p(mu | state) learned from every row's exact label puts that into
    # the model, and the guide refitted on draws from it inherits it
    "the same with a learned prior p(mu | state) (sd >= 0.08)": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "state:min_scale=0.08"],
    # fitted on the training runs it is over-confident on new ones (z-scores' sd 0.94 there,
    # 1.42 and 1.25 on the held-out runs); mixed with the population prior, the weight
    # fitted on the held-out runs' labels, it carries the runs it does not predict
    "p(mu | state) mixed with the population prior on held-out runs, paper guide": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "state:min_scale=0.08,population_mix=true",
        "--paper-guide"],
    # without the label update the decoder learns at the guide's draws, not at the labels
    # (gap_split: its model under the data's prior -0.973 / -1.014 against -1.042 above)
    "p(mu | state) mixed with the population prior on held-out runs": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "state:min_scale=0.08,population_mix=true"],
    "the same, the guide refitted at half recombined states": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "state:min_scale=0.08,population_mix=true",
        "--guide-states", "recombined"],
    # at the small scale the recombined slips keep the training runs' signs, and the test
    # maneuvers turn and brake the other way (guide_states.py, "guide states, small scale")
    "the same, the guide refitted at half mirrored states": [
        *_HYBRID_CUT, *_ON_DRAWS, "--prior", "state:min_scale=0.08,population_mix=true",
        "--guide-states", "mirrored"],
    # and rarely combine large slips of both kinds; the envelope draws every combination
    "the same, the guide refitted at half its envelope's states": _R5E,
    # a fresh, larger guide refitted on the row above's frozen models (guide_states.py
    # --guide, sections "guide size, cont/disc") halved KL(q || exact): here trained in full,
    # the tire model's fit without the guide's ELBO (the refit starts afresh, as there)
    "the posterior recipe, no warm start, a 6-component guide, 256-256-256": _R6,
    # the default recipe's hybrid decoder starts from the shipped tire file unless --tire
    # names another: a user with a tire of their own gives its file (R6 with it: section
    # "second tire, the posterior recipe with the larger guide"; the envelope row's before
    # it: "second tire, the posterior recipe"); the default's own is the last row
    "the posterior recipe, the data's own tire file": [*_R6, "--tire", "{data}/tire_front.tir"],
    # the refit's mixture guide leaves mass below the exact posterior's steep lower edge
    # (the friction the force needs), which the mass-covering KL barely charges; the
    # mode-seeking KL at weight 1 (the two summed: Jeffreys' divergence) charges it
    "the posterior recipe, the refit by the KL both ways": _POSTERIOR,
    "the posterior recipe by the KL both ways, the data's own tire file": [
        *_POSTERIOR, "--tire", "{data}/tire_front.tir"],
    # without the warm start the tire model's fit still moves the guide (through the labelled
    # rows' ELBO), to a start 1.2-3 times worse by the refit's held-out objective than the
    # guide as built, and fresh refits on the frozen models (guide_states.py) reached about
    # half the discrete seed 1's KL: here the refit starts from the guide as built
    "the posterior recipe, the refit from the guide as built": _R8,
    "the posterior recipe from the guide as built, the data's own tire file": [
        *_R8, "--tire", "{data}/tire_front.tir"],
    # which start ends better differs with the scale (R8 better on 2 of 4 paper-scale runs,
    # R7 on 4 of 4 small-scale ones): refit from both and keep the lower held-out objective
    "the posterior recipe, the refit from both starts": _R9,
    "the posterior recipe from both starts, the data's own tire file": [
        *_R9, "--tire", "{data}/tire_front.tir"],
    # w fitted on two held-out runs is as good as they are typical (0.18 on one second-tire
    # dataset whose test rows want about 0.5): fitted to every training run, out of fold.
    # Since stop 39 the default (population_fit=auto) is these rows where fewer than 10 runs
    # are held out (small scale) and the two rows above from 10 on (paper scale)
    "the posterior recipe from both starts, the population weight cross-fitted": [
        *_R9, "--prior", "state:min_scale=0.08,population_mix=true,population_fit=cross_fit"],
    "the posterior recipe from both starts, cross-fitted, the data's own tire file": [
        *_R9, "--prior", "state:min_scale=0.08,population_mix=true,population_fit=cross_fit",
        "--tire", "{data}/tire_front.tir"],
    # at small scale the adaptive envelope was neutral on the refit's held-out objective
    # (better on 2 of 6 demo seeds) and lowered the envelope KL a little (0.135 -> 0.128):
    # measured here at paper scale before it could become the default
    "the posterior recipe from both starts, the envelope drawn where the guide is worst": [
        *_R9, "--guide-states", "adaptive"],
    # a refit lands in optima whose KL differs up to twofold between starts (stop 30): a
    # third start, the first re-initialized under the seed, as a hedge on where it lands
    "the posterior recipe from both starts and one re-initialization": [
        *_R9, "--guide-restarts", "2"],
}


def _job(data: Path, work: Path, name: str, args: list[str], seed: int) -> Path:
    run = work / data.name / f"{slug(name)}-s{seed}"
    args = [a.replace("{data}", str(data)) for a in args]  # a row may name the data's files
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if not (run / "history.json").is_file():
        subprocess.run([*RFE, "train", str(data), "--out", str(run), "--seed", str(seed),
                        "--quiet", "--force", "--recipe", "paper", *args], check=True, env=env,
                       stdout=subprocess.DEVNULL)
    if not (run / "eval" / "metrics.json").is_file():
        # every run of a dataset is scored on the same test rows: the references once
        subprocess.run([*RFE, "evaluate", str(run), "--quiet", "--references",
                        str(work / data.name / "references.npz")], check=True, env=env,
                       stdout=subprocess.DEVNULL)
    check = run / "exact_check.json"
    if not check.is_file() or "sbc_pvalue_labels" not in json.loads(check.read_text()):
        subprocess.run([sys.executable, __file__, "--exact-check", str(run)], check=True,
                       env=env)
    fit = json.loads((run / "history.json").read_text()).get("guide_fit") or {}
    if (fit.get("val_loss") and "envelope_check" not in fit
            and not (run / "envelope_check.json").is_file()):
        subprocess.run([sys.executable, __file__, "--envelope-check", str(run)], check=True,
                       env=env)
    return run


def exact_check(run_dir: Path) -> None:
    """Write RUN/exact_check.json: VI against the run's exact posterior (quadrature)."""
    import torch

    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.references.compare import (
        ReferenceConfig,
        label_range,
        run_exact_check,
        run_model_sbc,
    )

    torch.set_num_threads(1)
    run = load_run(run_dir)
    tables = run_data(run)
    data = TireData.from_frame(tables.test, tuple(run.config["model"]["observe"]))
    res = run_exact_check(run.model, run.guide, data)
    labels = ReferenceConfig(sbc_range=label_range(tables.train["mu"].to_numpy()))
    res["sbc_pvalue_labels"] = run_model_sbc(run.model, run.guide, data, labels).chi2_pvalue
    (run_dir / "exact_check.json").write_text(json.dumps(res, indent=1) + "\n")


def envelope_check(run_dir: Path) -> None:
    """Write RUN/envelope_check.json: `rfe train`'s envelope check of a run whose history
    lacks it (trained before the check existed; the same split, states and seed give the
    figure `rfe train` would have written, which a run with it in its history reproduces)."""
    import torch

    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.envelope_check import run_envelope_check
    from rfe_pyro.inference.svi import split_and_label
    from rfe_pyro.inference.train_config import TrainConfig

    torch.set_num_threads(1)
    run = load_run(run_dir)
    train = TireData.from_frame(run_data(run).train, tuple(run.config["model"]["observe"]))
    data, val, _ = split_and_label(train, None, TrainConfig(**{**run.config["train"],
                                                                "progress": False}))
    res = run_envelope_check(run.model, run.guide, data.inputs, held_out=val.inputs)
    (run_dir / "envelope_check.json").write_text(json.dumps(res.to_dict(), indent=1) + "\n")


def _refit(run: Path, hist: dict) -> tuple[float, float] | None:
    """(the kept refit's best held-out objective, its envelope KL) from the run's history,
    or None without a refit on draws from the model."""
    fit = hist.get("guide_fit")
    if not fit or not fit.get("val_loss"):
        return None
    check = fit.get("envelope_check")
    if check is None and (run / "envelope_check.json").is_file():
        check = json.loads((run / "envelope_check.json").read_text())
    from rfe_pyro.inference.convergence import kept_val

    return kept_val(fit), (check or {}).get("envelope_kl_mean", float("nan"))


def _cell(values: list[float], fmt: str, pct: bool = False) -> str:
    v = np.asarray(values, dtype=float) * (100 if pct else 1)
    if len(v) == 1:
        return format(v[0], fmt)
    return f"{format(v.mean(), fmt)} ({format(v.max() - v.min(), fmt)})"


def _row(name: str, runs: list[Path]) -> str:
    ev = [json.loads((r / "eval" / "metrics.json").read_text()) for r in runs]
    ex = [json.loads((r / "exact_check.json").read_text()) for r in runs]
    hist = [json.loads((r / "history.json").read_text()) for r in runs]
    mu = [e["test"]["mu"] for e in ev]
    gap = [e["gap_to_oracle"]["vi"]["msll"] for e in ev if "gap_to_oracle" in e]
    cov = " / ".join(_cell([m["coverage"][k] for m in mu], ".1f", pct=True)
                     for k in ("68", "95", "99"))
    det = [e["deterministic"]["mu"]["mae"] for e in ev if "deterministic" in e]
    refit = [r for r in map(_refit, runs, hist) if r is not None]
    return " | ".join([
        name.replace("|", "\\|"), _cell([m["msll"] for m in mu], ".3f"),
        _cell(gap, ".3f") if gap else "-",
        _cell([m["crps"] for m in mu], ".4f"), _cell([x["kl_mean"] for x in ex], ".3f"),
        _cell([x["mean_diff_over_sd_median"] for x in ex], ".2f"),
        _cell([x["sd_ratio_median"] for x in ex], ".2f"),
        _cell([x["khat_share_above_0_7"] for x in ex], ".0f", pct=True),
        f"{np.median([x['sbc_pvalue'] for x in ex]):.2g}",
        f"{np.median([x['sbc_pvalue_labels'] for x in ex]):.2g}", cov,
        _cell([m["mae"] for m in mu], ".4f"), _cell(det, ".4f") if det else "-",
        _cell([r[0] for r in refit], ".3f") if refit else "-",
        _cell([r[1] for r in refit], ".3f") if refit else "-",
        _cell([h["seconds"] for h in hist], ".0f")])


def _scales(data: list[Path]) -> str:
    """The datasets' scale(s) as meta.json records them ("paper", "small")."""
    return " and ".join(sorted({json.loads((d / "meta.json").read_text())["scale"]
                                for d in data}))


HEADER = ("configuration | MSLL | gap to oracle | CRPS | KL(q‖exact) | median abs(Δmean)/sd | "
          "median sd ratio | k̂ > 0.7 % | SBC p | SBC p, labels' range | "
          "coverage 68 / 95 / 99 | MAE | L2 MAE | refit's held-out objective | envelope KL | "
          "train s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", type=Path, default=[])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--work", type=Path, default=Path("runs/study"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, help="Markdown file to write (default: print)")
    add_page_arguments(ap, "study")
    ap.add_argument("--exact-check", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--envelope-check", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.exact_check is not None:
        return exact_check(args.exact_check)
    if args.envelope_check is not None:
        return envelope_check(args.envelope_check)
    check_page(args)
    jobs = [(d, name, seed) for d in args.data for name in args.configs for seed in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(lambda j: _job(j[0], args.work, j[1], CONFIGS[j[1]], j[2]), jobs))
    runs = dict(zip(jobs, done, strict=True))
    lines = ["# Ablation study", "", "Written by `python benchmarks/study.py "
             + shlex.join(sys.argv[1:]) + "`; see the script's docstring for the columns.", ""]
    for d in args.data:
        meta = json.loads((d / "meta.json").read_text())
        lines += [f"## {d.name}: {meta.get('mu_mode', 'discrete')} friction, tire "
                  f"{meta['tire_front']['file']}, seeds {', '.join(map(str, args.seeds))}",
                  "", "| " + HEADER + " |",
                  "|" + "---|" * len(HEADER.split(" | ")),
                  *["| " + _row(n, [runs[(d, n, s)] for s in args.seeds]) + " |"
                    for n in args.configs], ""]
    text = "\n".join(lines)
    if args.results is not None:
        write_section(args.results, args.section, "\n".join(
            [f"## Ablation study, {_scales(args.data)} scale: "
             f"{', '.join(d.name for d in args.data)}", "",
             *[line.replace("## ", "### ", 1) if line.startswith("## ") else line
               for line in lines[2:]]]))
        print(f"wrote the {args.section} section of {args.results}")
    if args.out is None:
        print(text)
        return None
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return None


if __name__ == "__main__":
    main()
