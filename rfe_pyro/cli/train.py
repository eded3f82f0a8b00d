"""``rfe train``: the flags turned into the model, guide and training specs of a recipe, the
run trained (or resumed) and what it did printed."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rfe_pyro.cli.common import (
    COMMANDS,
    NEGATED_COLUMN,
    CLIError,
    Help,
    add_force,
    add_quiet,
    add_wheel_flags,
    finite,
    seed_number,
    use_threads,
    wheel_columns_of,
)

__all__ = ["add_train", "given_settings", "print_trained"]


def _data_file(path: Path, split: str = "train") -> Path:
    """A data folder's ``split`` file (.parquet, .csv or a compressed .csv), a folder of
    logs without one (a campaign: :mod:`~rfe_pyro.data.campaign`), or the file given."""
    if path.is_dir():
        from rfe_pyro.data.campaign import folder_logs, no_logs_reason
        from rfe_pyro.data.provenance import DATASET_FILES

        for name in DATASET_FILES[split]:
            if (path / name).exists():
                return path / name
        if folder_logs(path):
            return path
        raise CLIError(f"{path}: no {split}.parquet or {split}.csv in this directory, nor "
                       f"logs of a campaign (.parquet or .csv files){no_logs_reason(path)}")
    return path


def _label_sigma(text: str | None):
    """``HIGH,LOW`` (the informative prior's sd at high and at low excitation) as a
    :class:`~models.priors.LabelSigma`; None gives the default."""
    from models.priors import LabelSigma

    if text is None:
        return LabelSigma()
    try:
        high, low = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--label-sigma takes HIGH,LOW (two numbers, e.g. 0.03,0.3), "
                         f"got {text!r}") from None
    return LabelSigma(high_excitation=high, low_excitation=low)


def given_settings(args: argparse.Namespace) -> tuple[dict, dict, dict]:
    """The model, guide and training fields the user's flags set: those a recipe may set
    only where the flag was given (its default is None), the budget always."""
    from rfe_pyro.parts import parse_part

    model: dict = {"observe": tuple(s.strip() for s in args.observe.split(","))}
    guide: dict = {}
    for kind, spec in (("prior", model), ("likelihood", model), ("decoder", model),
                       ("guide", guide)):
        if getattr(args, kind) is not None:
            spec[kind], spec[f"{kind}_args"] = parse_part(getattr(args, kind))
    if args.hidden is not None:
        model["hidden"] = tuple(args.hidden)
    if args.guide_hidden is not None or args.hidden is not None:
        # --hidden sizes both networks unless --guide-hidden sizes the encoder
        guide["hidden"] = tuple(args.guide_hidden or args.hidden)
    if args.label_sigma is not None:
        model["label_sigma"] = _label_sigma(args.label_sigma)
    if args.paper_guide:
        guide["label_update"] = False
    train = {k: getattr(args, k) for k in ("labelled_fraction", "supervised_weight", "cut",
                                           "validate_on", "guide_fit", "guide_states", "warm_start",
                                           "reverse_kl", "guide_start", "guide_restarts")
             if getattr(args, k) is not None}
    if args.guide_steps is not None:
        train["guide_steps"] = args.guide_steps
    train.update(steps=args.steps, batch_size=args.batch_size, lr=args.lr, elbo=args.elbo,
                 num_particles=args.particles, seed=args.seed, progress=not args.quiet,
                 patience=args.patience, checkpoint_every=args.checkpoint_every)
    return model, guide, train


def _cmd_train(args: argparse.Namespace) -> None:
    from models import DECODERS
    from rfe_pyro.data.campaign import folder_logs, load_training
    from rfe_pyro.data.io import parse_column_map
    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.data.training_checks import training_warnings
    from rfe_pyro.data.validation import unmapped_look_alikes
    from rfe_pyro.inference.recipes import RECIPES
    from rfe_pyro.inference.svi import check_labels
    from rfe_pyro.inference.workflow import resume_run, train_run
    from rfe_pyro.physics.tir import default_tire_path, read_tir

    use_threads(1)  # tiny networks: one intra-op thread is fastest, also on a busy machine
    if args.workers is not None and args.workers < 1:
        raise CLIError(f"rfe train: --workers must be >= 1, got {args.workers}")
    if args.resume is not None:
        if args.data is not None or args.out is not None:
            raise CLIError("rfe train --resume RUN takes no DATA or --out: the checkpoint "
                           "knows them")
        run = resume_run(args.resume, workers=_workers(args.workers))
        print_trained(run, args.resume)
        return
    if args.data is None or args.out is None:
        raise CLIError("rfe train: give DATA and --out RUN (or --resume RUN)")
    check_target(args.out, "run", args.force)
    src = _data_file(args.data)
    columns = parse_column_map(args.columns)
    recipe = RECIPES[args.recipe]
    try:
        mspec, gspec, tcfg = recipe.specs(*given_settings(args))
    except ValueError as exc:
        hint = (f" (--recipe {args.recipe} set the others: give a flag to change one, or "
                "start from --recipe paper)" if args.recipe != "paper" else "")
        raise CLIError(f"rfe train: {exc}{hint}") from None
    require = ("kappa", "alpha", "Fz", *mspec.observe, "mu")
    layout = wheel_columns_of(args)
    df = load_training(src, columns, require, args.alpha_unit, wheel_columns=layout)
    if src.is_dir():  # a campaign: each log a run (or its own runs)
        print(f"campaign {src}: {len(folder_logs(src))} logs, "
              f"{df['run_id'].nunique()} runs")
    elif alike := unmapped_look_alikes(df.columns, ("run_id",)):
        # the runs are what validation holds out: without them the fit cannot start
        raise CLIError(f"{src}: has no run_id column, but {alike['run_id']!r} looks like one; "
                       f"map it with --columns run_id={alike['run_id']} (validation holds out "
                       "whole runs)")
    try:  # too few labels in one line, before the warnings about them
        check_labels(TireData.from_frame(df, mspec.observe), tcfg)
    except ValueError as exc:
        raise CLIError(f"rfe train: {src}: {exc}") from None
    for line in training_warnings(df, mspec.observe):  # before the long work, to stop it
        print(f"warning: {line}", file=sys.stderr)
    needs_tire = "tire" in DECODERS.entry(mspec.decoder).parameters()
    tire = read_tir(args.tire or default_tire_path()) if needs_tire else None
    try:
        run = train_run(df, args.out, mspec, gspec, tcfg, tire=tire,
                        baseline=not args.no_baseline, force=args.force, data_file=src,
                        data_info={"columns": columns, "alpha_unit": args.alpha_unit,
                                   **({} if layout is None
                                      else {"wheel_columns": layout.to_dict()})},
                        workers=_workers(args.workers))
    except ValueError as exc:
        raise CLIError(f"rfe train: {exc}") from None
    print_trained(run, args.out)


def _workers(given: int | None) -> int:
    """Processes for the run (the refit's starts side by side, the L2 baseline beside the
    fit): ``given``, or the cores other processes leave free (the same bytes either way)."""
    if given is not None:
        return given
    from rfe_pyro.cli.threads import free_cores

    return free_cores()


def _warn_unconverged(what: str, watched: str, fix: str, conv: dict) -> None:
    """One stderr line when a fit's convergence report (from
    ``rfe_pyro.inference.convergence.judge_curve``) says it was cut short: its figures are not those
    of a finished fit."""
    if not conv or conv["converged"]:
        return
    slope = conv.get("val_slope_per_1000_steps")
    change = ("too few validation checks to tell" if slope is None else
              f"{watched} changing by {slope:.3g} nats/row per 1000 steps")
    print(f"warning: {what}NOT converged ({conv['reason']}; {change}); {fix} before trusting "
          "the estimates", file=sys.stderr)


def print_trained(run, out: Path) -> None:
    h, m, g = run.history, run.config["model"], run.config["guide"]
    from rfe_pyro.evaluation.report import population_fit_clause
    from rfe_pyro.inference.convergence import kept_val

    best = kept_val(h)
    refit = h.get("guide_fit") or {}
    # history's seconds count the whole fit; the first phase's are what the refit leaves
    first_s = h["seconds"] - refit.get("seconds", 0.0)
    print(f"trained {m['decoder']} decoder, {m['prior']} prior, {m['likelihood']} "
          f"likelihood, {g['guide']} guide on {run.config['data']['rows']:,} rows"
          f"{_unlabelled_clause(run.config['data'])}: "
          f"{h['steps_run']} steps in {first_s:.0f} s, best validation -ELBO "
          f"{best:.3f} nats/row at step {h['best_step']}"
          f"{' (early stop)' if h['stopped_early'] else ''}")
    cal = h.get("prior_calibration") or {}
    if cal:
        print(f"then the prior's population weight fitted to "
              f"{population_fit_clause(cal, rows=True)}: "
              f"w = {cal['population_weight']:.3f} (their -log p(mu) "
              f"{cal['held_out_nll_state_only']:.3f} -> {cal['held_out_nll']:.3f} nats/row)")
    if refit:
        best_ce = kept_val(refit)
        drawn = run.config["train"].get("guide_fit") == "simulated"
        how = " on draws from its model" if drawn else ""
        both = run.config["train"].get("reverse_kl", 0.0)  # > 0 only on draws
        watched = f"cross-entropy + {both:g} x -ELBO" if both else "cross-entropy"
        starts = refit.get("starts") or []
        own_s = starts[refit["chosen"]]["seconds"] if starts else refit["seconds"]
        print(f"then the guide refitted to its model's exact posterior{how}"
              f"{' by the KL both ways' if both else ''}: "
              f"{refit['steps_run']} steps in {own_s:.0f} s, best validation "
              f"{watched} {best_ce:.3f} nats/row at step {refit['best_step']}")
        if starts:
            print(f"  of {len(starts)} starts, kept start {refit['chosen'] + 1} "
                  f"({starts[refit['chosen']]['start']}): their best "
                  + ", ".join(f"{st['start']} {st['best_val']:.3f}" for st in starts)
                  + f" in {refit['seconds']:.0f} s in all"
                  + (f" ({refit['workers']} processes side by side)"
                     if refit.get("workers", 1) > 1 else ""))
    if refit.get("envelope_check"):
        from rfe_pyro.inference.envelope_check import check_envelope

        passed, message = check_envelope(refit["envelope_check"])
        print(f"  {message}" if passed else f"warning: {message}",
              file=sys.stdout if passed else sys.stderr)
    if base := h.get("baseline"):
        _print_baseline(base)
    _warn_unconverged("", "validation -ELBO", "train longer (--steps)",
                      h.get("convergence", {}))
    _warn_unconverged("the guide's refit ", "its validation", "give it more steps "
                      "(--guide-steps)", refit.get("convergence", {}))
    print(f"wrote {out}")


def _unlabelled_clause(data: dict) -> str:
    """" (N without mu: unlabelled)" where the training table had rows without ``mu``."""
    n = data.get("rows_without_mu", 0)
    return f" ({n:,} without mu: unlabelled)" if n else ""


def _print_baseline(base: dict) -> None:
    """The L2 baseline's line (none for a history written before it recorded its steps)."""
    if "steps_run" not in base:
        return
    steps, losses = base.get("val_steps", []), base.get("val_mse", [])
    best = (f", validation MSE {losses[steps.index(base['best_step'])]:.5f} at step "
            f"{base['best_step']}" if base["best_step"] in steps else "")
    where = (f" beside the fit, in its own process (the fit waited {base['waited']:.0f} s "
             "for it)" if base.get("beside") else "")
    print(f"and the L2 baseline: {base['steps_run']} steps in {base['seconds']:.0f} s"
          f"{best}{where}")


def _recipes_say(get) -> str:
    """What each recipe sets for one flag, for its help: " (posterior: X; paper: Y)"."""
    from rfe_pyro.inference.recipes import RECIPES

    return " (" + "; ".join(f"{name}: {get(*r.specs())}" for name, r in RECIPES.items()) + ")"


def add_train(sub) -> None:
    from guides import GUIDES
    from models import DECODERS, LIKELIHOODS, PRIORS
    from rfe_pyro.inference.recipes import DEFAULT_RECIPE, RECIPES
    from rfe_pyro.inference.train_config import ADAPTIVE_EVERY, ELBOS, GUIDE_STARTS, GUIDE_STATES
    from rfe_pyro.parts import format_part
    from rfe_pyro.physics.tir import default_tire_path

    tr = sub.add_parser(
        "train", help=COMMANDS["train"],
        description="Learn p(F | mu, kappa, alpha, Fz) and q(mu | F, kappa, alpha, Fz) jointly "
        "by SVI, and the L2 baseline; write a run folder. A checkpoint is kept beside it while "
        "training; after an interruption, rfe train --resume RUN continues. Each part is "
        "NAME or NAME:arg=value,arg=value (e.g. --prior truncnormal:low=0,high=1.2).",
        formatter_class=Help)
    tr.add_argument("data", type=Path, nargs="?", help="folder with train.parquet (rfe "
                    "simulate), a Parquet/CSV file in the data schema, or a folder of logs (a "
                    "campaign: each log a run, named by its file, or its own runs NAME:RUN); "
                    "a row without mu is an unlabelled row")
    tr.add_argument("--out", type=Path, help="run folder to write (new, empty, or an earlier "
                    "run with --force)")
    tr.add_argument("--resume", type=Path, metavar="RUN", help="continue the interrupted "
                    "training of RUN from its last checkpoint (same result as uninterrupted)")
    tr.add_argument("--recipe", choices=tuple(RECIPES), default=DEFAULT_RECIPE,
                    help="the model, guide and use of the labels to start from; each flag "
                    "below replaces one of its values. " + "; ".join(
                        f"{k}: {r.summary}" for k, r in RECIPES.items()))
    tr.add_argument("--prior", metavar="NAME[:ARGS]",
                    help=f"prior on mu; registered: {PRIORS.describe()}" + _recipes_say(
                        lambda m, g, t: format_part(m.prior, m.prior_args)))
    tr.add_argument("--likelihood", metavar="NAME[:ARGS]",
                    help=f"force likelihood; registered: {LIKELIHOODS.describe()}" + _recipes_say(
                        lambda m, g, t: format_part(m.likelihood, m.likelihood_args)))
    tr.add_argument("--decoder", metavar="NAME[:ARGS]",
                    help=f"tire model: mlp (paper), mf (Magic Formula, learnable), hybrid (MF + "
                    f"MLP), brush (learnable brush model); registered: {DECODERS.describe()}"
                    + _recipes_say(lambda m, g, t: format_part(m.decoder, m.decoder_args)))
    tr.add_argument("--guide", metavar="NAME[:ARGS]",
                    help="amortized Normal (paper), bounded (TruncatedNormal; needs a bounded "
                    f"prior), per-row (non-amortized); registered: {GUIDES.describe()}"
                    + _recipes_say(lambda m, g, t: format_part(g.guide, g.guide_args)))
    tr.add_argument("--tire", type=Path, help="initial .tir for the mf and hybrid decoders "
                    f"(default: the shipped sample tire, {default_tire_path().name})")
    tr.add_argument("--labelled-fraction", type=finite,
                    help="share of the training rows with mu that get the informative prior "
                    "N(mu_GT, sigma^2) (a row without mu is unlabelled)"
                    + _recipes_say(lambda m, g, t: t.labelled_fraction))
    tr.add_argument("--observe", default="Fx,Fy", help="observed forces: Fx,Fy or Fx,Fy,Mz")
    tr.add_argument("--hidden", type=int, nargs="+", metavar="N",
                    help="hidden layer sizes of the decoder and, unless --guide-hidden is "
                    "given, the encoder" + _recipes_say(
                        lambda m, g, t: " ".join(map(str, m.hidden))))
    tr.add_argument("--guide-hidden", type=int, nargs="+", metavar="N",
                    help="hidden layer sizes of the encoder alone (else --hidden's)"
                    + _recipes_say(lambda m, g, t: " ".join(map(str, g.hidden))))
    tr.add_argument("--elbo", choices=ELBOS, default="meanfield",
                    help="TraceMeanField_ELBO (analytic KL, paper), Trace_ELBO, iwae "
                    "(the importance-weighted bound per row; use --particles > 1) "
                    "or rws (reweighted wake-sleep, per-row weights: the guide fits the "
                    "mass-covering KL; needs --particles > 1)")
    tr.add_argument("--particles", type=int, default=1, help="samples per row and step")
    tr.add_argument("--validate-on", choices=("objective", "unlabelled", "labelled"),
                    help="early stopping on the training objective of held-out runs, on "
                    "their unlabelled -ELBO only, or (--cut with --guide-fit exact or "
                    "simulated) on their labelled rows' objective: all the tire model learns "
                    "from under the cut" + _recipes_say(lambda m, g, t: t.validate_on))
    tr.add_argument("--steps", type=int, default=20000, help="maximum SVI steps")
    tr.add_argument("--guide-steps", type=int, metavar="N",
                    help="maximum steps of the guide's refit (--guide-fit exact or simulated; "
                    "default: --steps; unused without a refit)")
    tr.add_argument("--batch-size", type=int, default=1024, help="rows per SVI step")
    tr.add_argument("--lr", type=finite, default=1e-3, help="Adam learning rate")
    tr.add_argument("--seed", type=seed_number, default=0, help="random seed; one seed gives "
                    "byte-identical weights")
    tr.add_argument("--checkpoint-every", type=int, default=1000,
                    help="SVI steps between checkpoints (for --resume)")
    tr.add_argument("--columns", help="column mapping for other names, e.g. "
                    f"kappa=SR,alpha=SA{NEGATED_COLUMN}")
    tr.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad",
                    help="unit of the slip-angle column")
    add_wheel_flags(tr, "read a row per wheel (a run's wheels stay one run)")
    tr.add_argument("--label-sigma", metavar="HIGH,LOW",
                    help="sd of the informative prior N(mu_GT, sigma^2) at high and at low "
                    "excitation (wide where the forces say little; exact labels, as from "
                    "the simulator, allow 0.005,0.005)" + _recipes_say(
                        lambda m, g, t: f"{m.label_sigma.high_excitation:g},"
                        f"{m.label_sigma.low_excitation:g}"))
    tr.add_argument("--supervised-weight", type=finite,
                    help="weight of the labelled term -log q(mu_GT | F) (Kingma et al. 2014)"
                    + _recipes_say(lambda m, g, t: f"{t.supervised_weight:g}"))
    tr.add_argument("--patience", type=int, default=8,
                    help="validation checks (every 250 steps) without improvement before "
                    "early stopping")
    tr.add_argument("--cut", action=argparse.BooleanOptionalAction,
                    help="cut feedback: the tire model learns from the labelled rows only, the "
                    "guide from every row's ELBO under that model (the latent keeps meaning "
                    "friction; q follows its model's posterior)"
                    + _recipes_say(lambda m, g, t: "--cut" if t.cut else "--no-cut"))
    tr.add_argument("--guide-fit", choices=("elbo", "exact", "simulated"),
                    help="with --cut, the guide's objective: every row's ELBO; or, the model "
                    "frozen, the mass-covering KL to its exact posterior on the training rows "
                    "(exact, 1-D quadrature) or on fresh draws from it at their states "
                    "(simulated: it generalizes to other runs)"
                    + _recipes_say(lambda m, g, t: t.guide_fit))
    tr.add_argument("--guide-states", choices=GUIDE_STATES,
                    help="with --guide-fit simulated, the states it draws at: the training "
                    "rows', or half of them recombined from the columns' marginals (states "
                    "other maneuvers reach; the minimum stays the model's posterior), mirrored "
                    "(recombined with random slip signs), envelope (half drawn evenly over "
                    "the rows' range of slips and loads) or adaptive (that half drawn where "
                    "the guide's KL to its model's posterior was largest, redrawn every "
                    f"{ADAPTIVE_EVERY} steps; not the default: neutral on six demo seeds' "
                    "held-out objective)"
                    + _recipes_say(lambda m, g, t: t.guide_states))
    tr.add_argument("--warm-start", action=argparse.BooleanOptionalAction,
                    help="with --guide-fit exact or simulated, whether the tire model's fit "
                    "also trains the guide by every row's ELBO before its refit (a warm "
                    "start; without it each of that fit's steps takes about 30 %% less time)"
                    + _recipes_say(lambda m, g, t: "--warm-start" if t.warm_start
                                   else "--no-warm-start"))
    tr.add_argument("--reverse-kl", type=finite, metavar="W",
                    help="with --guide-fit simulated, the weight of the mode-seeking KL(q || p) "
                    "beside the mass-covering KL in the refit (one draw from q per row; 0: off): "
                    "it charges q for mass where the exact posterior has none"
                    + _recipes_say(lambda m, g, t: f"{t.reverse_kl:g}"))
    tr.add_argument("--guide-start", choices=GUIDE_STARTS,
                    help="where the guide's refit starts: the guide as the tire model's fit "
                    "left it (trained: the labelled rows' ELBO moves it), as it was built "
                    "(built, with --no-warm-start), or both, keeping the refit with the lower "
                    "held-out objective (one more refit)"
                    + _recipes_say(lambda m, g, t: t.guide_start))
    tr.add_argument("--guide-restarts", type=int, metavar="K",
                    help="with --guide-fit exact or simulated, refit the guide from K starts "
                    "(the guide --guide-start names, both with 'both', then K - 1 "
                    "re-initializations of the first under the seed) and "
                    "keep the one with the lowest held-out objective; each start costs one "
                    "refit" + _recipes_say(lambda m, g, t: str(t.guide_restarts)))
    tr.add_argument("--workers", type=int, metavar="N",
                    help="processes side by side: the guide's refit starts (--guide-start "
                    "both, --guide-restarts) and, with N > 1, the L2 baseline beside the fit; "
                    "the same bytes with any N (default: the cores other processes leave "
                    "free)")
    tr.add_argument("--paper-guide", action="store_true",
                    help="labelled rows use the plain amortized q (the paper) instead of q "
                    "updated in closed form by their informative prior")
    tr.add_argument("--no-baseline", action="store_true", help="skip the L2 baseline")
    add_force(tr, "run")
    add_quiet(tr)
    tr.set_defaults(func=_cmd_train)
