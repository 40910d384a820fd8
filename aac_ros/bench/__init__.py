"""Benchmarks (`aac-ros bench ...`): JSON figures with medians and same-run baselines."""
