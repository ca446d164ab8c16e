"""Evaluation harness behind `evaluate`, `compare` and the benchmarks."""
