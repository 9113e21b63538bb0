"""Evaluation: the ``cavftc`` command line, the paper's example, the reproduction, benchmarks."""
