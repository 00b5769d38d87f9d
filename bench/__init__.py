"""Benchmarks with same-run baselines (see run.py)."""
