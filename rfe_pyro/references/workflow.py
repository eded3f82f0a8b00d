"""Compare a saved run's amortized posterior with NUTS and the exact posterior on a subset
of rows, and write the reference folder."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from rfe_pyro.data.jsonio import json_dumps
from rfe_pyro.data.tensors import TireData
from rfe_pyro.evaluation.workflow import close_figures
from rfe_pyro.inference.workflow import load_run

__all__ = ["reference_run"]


def reference_run(run_dir: str | Path, data: pd.DataFrame, config=None, *,
                  out_dir: str | Path | None = None, force: bool = False,
                  data_files: dict | None = None) -> tuple[dict, Path]:
    """NUTS, quadrature and VI on a subset of ``data`` for a saved run; writes ``out_dir``
    (default RUN_DIR/reference/: metrics.json, netCDF, figures, report.md), replacing an
    earlier reference only with ``force``."""
    import arviz as az

    from guides import PerRowGuide
    from rfe_pyro.data.outputs import building, check_target
    from rfe_pyro.plots.reference import plot_gaps_khat, plot_intervals, plot_sbc
    from rfe_pyro.references.compare import ReferenceConfig, compare_to_references

    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "reference"
    check_target(out, "reference", force)
    run = load_run(run_dir)
    cfg = config or ReferenceConfig()
    td = TireData.from_frame(data, tuple(run.config["model"]["observe"]))
    res = compare_to_references(
        run.model, run.guide, td, lambda n, loc, scale: PerRowGuide(n, loc, scale), cfg)
    metrics = res.metrics
    if data_files is not None:
        metrics["data"] = data_files
    nuts = res.nuts.samples.reshape(-1, metrics["points"])
    figs = {
        "intervals.png": plot_intervals(res.inputs, nuts, res.vi_lo, res.vi_hi,
                                        res.exact.mean),
        "gaps_khat.png": plot_gaps_khat(res.inputs, res.gaps.amortization,
                                        res.gaps.approximation, res.psis.khat),
        "sbc.png": plot_sbc(res.sbc.ranks, res.sbc.num_draws, res.sbc.z,
                            res.sbc.contraction),
    }
    both = az.summary(res.nuts.idata, var_names=["mu"]).head(8)
    vi = az.summary(res.vi_idata, var_names=["mu"], kind="stats").head(8)
    with building(out, "reference", force, command="rfe reference") as tmp:
        res.nuts.idata.to_netcdf(str(tmp / "nuts.nc"))
        res.vi_idata.to_netcdf(str(tmp / "vi.nc"))
        for name, fig in figs.items():
            fig.savefig(tmp / name, dpi=100)
        (tmp / "metrics.json").write_text(json_dumps(metrics, indent=2) + "\n")
        (tmp / "report.md").write_text(_reference_report(metrics, both, vi, list(figs)))
    close_figures(figs)
    return metrics, out


def _sbc_by_truth_lines(bins: list[dict] | None) -> list[str]:
    """SBC's z-scores by quintile of the truth, VI beside the exact posterior on the same
    replicates: where over the prior q departs (even the exact posterior's z has a mean by
    bin, shrinking towards the prior)."""
    if not bins:
        return []
    return ["SBC by the truth drawn (quantile bins; z = (mean - truth) / sd, VI beside the "
            "exact posterior on the same replicates):", "",
            "| truth | replicates | VI z mean / sd | exact z mean / sd |", "|---|---|---|---|",
            *[f"| {b['truth'][0]:.2f} to {b['truth'][1]:.2f} | {b['replicates']} | "
              f"{b['z_mean']:+.3f} / {b['z_sd']:.3f} | {b['ref_z_mean']:+.3f} / "
              f"{b['ref_z_sd']:.3f} |" for b in bins], ""]


def _sbc_prior(mu_range: list | None) -> str:
    """How SBC drew mu, for the report."""
    if mu_range is None:
        return "mu from the model's whole prior"
    return f"mu from the model's prior on [{mu_range[0]:.3g}, {mu_range[1]:.3g}]"


def _kl_by_shape_row(w: dict) -> str:
    """The report's line on where the mean KL sits (:func:`run_kl_by_shape`)."""
    return (f"| VI vs exact: share of the KL on the {w['top']:.0%} of rows with the most; "
            f"mean KL on rows whose exact posterior has abs(skewness) > "
            f"{w['skewed_threshold']:g} ({w['skewed_rows']:.0%} of rows) vs the rest | "
            f"{w['top_share']:.0%}; {w['skewed_mean']:.3f} vs {w['other_mean']:.3f} |")


def _reference_report(m: dict, nuts_summary, vi_summary, figs: list[str]) -> str:
    from rfe_pyro.evaluation.report import data_table

    n, v, g = m["nuts"], m["vi_vs_nuts"], m["gap"]
    lines = [
        "# VI vs NUTS vs exact", "",
        f"{m['points']} rows spanning excitation and friction; the trained model fixed.", "",
        "| check | value |", "|---|---|",
        f"| NUTS r_hat max (share of rows > 1.01) | {n['rhat_max']:.3f} "
        f"({n['rhat_share_above_1_01']:.1%}) |",
        f"| NUTS ESS bulk / tail min | {n['ess_bulk_min']:.0f} / {n['ess_tail_min']:.0f} |",
        f"| NUTS divergences | {n['divergences']} |",
        f"| NUTS step sizes | {', '.join(f'{s:.3g}' for s in n['step_sizes'])} |",
        f"| NUTS vs exact: W1 / sd max, median (share > 0.05) | "
        f"{m['nuts_vs_exact']['w1_over_sd_max']:.3f}, "
        f"{m['nuts_vs_exact']['w1_over_sd_median']:.3f} "
        f"({m['nuts_vs_exact']['w1_over_sd_share_above_0_05']:.1%}) |",
        f"| NUTS vs exact: W1 over its Monte Carlo floor (1.28 / sqrt(ESS)) median, max "
        f"(share > 2) | {m['nuts_vs_exact']['w1_over_noise_floor_median']:.2f}, "
        f"{m['nuts_vs_exact']['w1_over_noise_floor_max']:.2f} "
        f"({m['nuts_vs_exact']['share_above_2x_noise_floor']:.1%}) |",
        f"| exact posterior: share of rows with > 1 % mass outside mu in [0, 1.5] | "
        f"{m['exact']['rows_with_mass_outside_0_1p5_above_1pct']:.1%} |",
        f"| VI vs NUTS: median mean diff / sd | {v['mean_diff_over_sd_median']:.3f} |",
        f"| VI vs NUTS: median sd ratio | {v['sd_ratio_median']:.3f} |",
        f"| VI vs exact: median W1 / sd, mean KL(q\\|\\|p) (its standard error over rows) | "
        f"{m['vi_vs_exact']['w1_over_sd_median']:.3f}, {m['vi_vs_exact']['kl_mean']:.3f} "
        f"({m['vi_vs_exact']['kl_se']:.3f}) |",
        _kl_by_shape_row(m["vi_vs_exact"]["kl_by_shape"]),
        f"| amortization gap (mean, nats) | {g['amortization_mean']:.3f} |",
        f"| approximation gap (mean, nats) | {g['approximation_mean']:.3f} |",
        f"| PSIS share k-hat > 0.7 | {m['psis']['khat_share_above_0_7']:.1%} |",
        f"| SBC chi2 p-value ({_sbc_prior(m['sbc'].get('mu_range'))}): VI; the exact "
        f"posterior on the same replicates | {m['sbc']['pvalue']:.3g}; "
        f"{m['sbc']['exact_pvalue']:.3g} |",
        f"| seconds per row: NUTS / VI | {n['seconds_per_row']:.3g} / "
        f"{m['vi']['seconds_per_row']:.2g} |", "",
        "Checks: " + "; ".join(f"{k}: {val}" for k, val in m["checks"].items()), "",
        *_sbc_by_truth_lines(m["sbc"].get("by_truth")),
        *data_table(m.get("data", {})),
        "## ArviZ summaries (first rows)", "", "NUTS (`nuts.nc`):", "",
        "```\n" + str(nuts_summary) + "\n```",
        "", "VI (`vi.nc`):", "", "```\n" + str(vi_summary) + "\n```", "", "## Figures", "",
        *[f"![{f}]({f})" for f in figs], ""]
    return "\n".join(lines)
