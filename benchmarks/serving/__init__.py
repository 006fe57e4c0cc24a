"""Policy server latency and throughput (``python -m benchmarks.serving``)."""
