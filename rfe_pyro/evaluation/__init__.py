"""Evaluation: the paper's measures, scoring a run against the references, reports."""
