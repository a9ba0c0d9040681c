"""Stress on real processes: fault scenarios, fuzzing of the decoders, soak runs."""
