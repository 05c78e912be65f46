"""Simulation: lap logs, synthetic data, the batched closed loop and its metrics."""
