"""torchdrift: learning-based autonomous drifting in PyTorch.

Implements "GP-enhanced Autonomous Drifting Framework using ADMM-based iLQR": a
nominal single-track drift model, high-fidelity plants, GP residual learning,
drift equilibria, look-ahead path tracking and a batched ADMM-based iLQR.
"""

__version__ = "0.1.0"
