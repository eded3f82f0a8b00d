"""Figures. Every function returns a :class:`matplotlib.figure.Figure` and never saves it."""

from rfe_pyro.plots.data import plot_coverage, plot_maneuver_overview
from rfe_pyro.plots.tire import plot_tire_curves
from rfe_pyro.plots.training import plot_loss

__all__ = ["plot_coverage", "plot_maneuver_overview", "plot_tire_curves", "plot_loss"]
