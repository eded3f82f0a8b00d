"""rfe_pyro: road friction estimation by amortized variational inference, on Pyro."""

__version__ = "0.1.0"
