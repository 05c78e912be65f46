"""Belief-space optimal control: the drift OCP, batched iLQR, ADMM-iLQR, IPOPT baseline, MPC."""

from torchdrift.control.admm import ADMMiLQR, ADMMSettings
from torchdrift.control.ilqr import ILQR, ILQRSettings, QuadraticCost
from torchdrift.control.mpc import MPC
from torchdrift.control.ocp import DriftOCP, OCPSettings
from torchdrift.control.result import SolverResult, SolverStatus, WarmStart

__all__ = [
    "ILQR",
    "MPC",
    "ADMMSettings",
    "ADMMiLQR",
    "DriftOCP",
    "ILQRSettings",
    "OCPSettings",
    "QuadraticCost",
    "SolverResult",
    "SolverStatus",
    "WarmStart",
]
