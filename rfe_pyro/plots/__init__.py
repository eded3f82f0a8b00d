"""Figures. Every function returns a :class:`matplotlib.figure.Figure` and never saves it."""

from .tire import plot_tire_curves

__all__ = ["plot_tire_curves"]
