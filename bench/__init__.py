"""Benchmarks: one command each (`python -m bench.<name>`), printing a table and writing JSON to
bench/results/. Speed and memory targets live here, never in timed tests."""
