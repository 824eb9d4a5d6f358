"""Throughput benchmarks (``python -m benchmarks.throughput``) and the Brax PPO reference runner."""
