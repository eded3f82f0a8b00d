"""Figures. Every function returns a :class:`matplotlib.figure.Figure` and never saves it."""

from .data import plot_coverage, plot_maneuver_overview
from .tire import plot_tire_curves
from .training import plot_loss

__all__ = ["plot_coverage", "plot_maneuver_overview", "plot_tire_curves", "plot_loss"]
