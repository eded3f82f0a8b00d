"""rfe_pyro."""
