"""References: exact posteriors by quadrature (oracle and model), NUTS, VI-vs-reference
diagnostics.
"""
