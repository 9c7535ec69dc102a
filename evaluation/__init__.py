"""Evaluation: test corruptions, metrics, the embedded benchmark world, the harness, reports."""
