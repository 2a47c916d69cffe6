"""Benchmark scripts (`python -m resad_jax.benchmarks.<name>`); they print tables, never assert."""
