"""The timing study: loop lateness and compute time beside cyclictest, bus latency, benchmarks."""
