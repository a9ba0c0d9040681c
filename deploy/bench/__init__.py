"""Benchmarks: the vision pipeline, closed-loop latency and scale, the emulated rig's latency per stage."""
