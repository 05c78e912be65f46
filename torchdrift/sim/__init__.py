"""Simulation: synthetic data, the batched closed loop, its metrics and reports."""
