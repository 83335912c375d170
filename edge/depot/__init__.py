"""Depot-side analysis: aggregates over passes and days, plots, comparison with the truth, calibration (docs/architecture.md)."""
