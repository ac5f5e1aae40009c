"""Benchmarks that print ratios measured in one run; run each as a script."""
