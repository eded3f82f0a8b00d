"""Inference: SVI with early stopping and checkpoints, the L2 baseline, predictions, run folders."""
