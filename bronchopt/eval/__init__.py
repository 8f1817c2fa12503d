"""Evaluation: metrics, benchmark tables, reports and figures."""
