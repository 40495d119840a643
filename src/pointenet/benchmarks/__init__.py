"""Benchmarks: the literal reference implementation and the side-by-side timing runner."""
