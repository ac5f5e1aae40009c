"""Benchmarks that print ratios measured in one run (DESIGN §3); run each as a script."""
