"""Evaluation: rollouts, the paper's protocols (App. A.6), statistics and reports."""
