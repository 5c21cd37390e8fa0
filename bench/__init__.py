"""Benchmarks of bilateral_slice and gave: `python -m bench --help`."""
