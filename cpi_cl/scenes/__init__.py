"""Simulated CPI scenes: the forward model that makes datasets and frames for the
demo, the tests and the benchmarks.

May import: every layer below the entry points (not distributed, not cli).
"""
