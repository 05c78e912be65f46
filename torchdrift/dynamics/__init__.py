"""Vehicle models: the nominal drift model, the high-fidelity plants, integrators."""

from torchdrift.dynamics.integrators import euler, rk4
from torchdrift.dynamics.nominal import NominalModel, NominalParams, VehicleParams
from torchdrift.dynamics.plant import (
    ForceActuatedPlant,
    ForceActuatedPlantParams,
    Plant,
    WheelDynamicsPlant,
    WheelDynamicsPlantParams,
    make_plant,
)

__all__ = [
    "ForceActuatedPlant",
    "ForceActuatedPlantParams",
    "NominalModel",
    "NominalParams",
    "Plant",
    "VehicleParams",
    "WheelDynamicsPlant",
    "WheelDynamicsPlantParams",
    "euler",
    "make_plant",
    "rk4",
]
