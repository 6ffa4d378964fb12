"""Benchmarks of the edge runtime and the trainer, run from the repository root as ``python -m bench.<name>``."""
