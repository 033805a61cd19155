"""Vehicle model: parameters, kinematics (eq 1, 2), dynamics (eq 3-5), uncertainty, RK4 plant.

Pure numpy: no I/O, no clocks, no CAN. Identical in the offline simulation, the plant emulator and replay.
"""

from mwov_hil.model.params import VehicleParams
from mwov_hil.model.kinematics import (
    body_to_wheels,
    wheels_to_body,
    inverse_kinematics_matrix,
    forward_kinematics_matrix,
    roller_null_mode,
    body_to_world,
    world_to_body,
)
from mwov_hil.model.inertia import inertia_matrix, printed_m0, derived_m, kinetic_energy

__all__ = [
    "VehicleParams",
    "body_to_wheels",
    "wheels_to_body",
    "inverse_kinematics_matrix",
    "forward_kinematics_matrix",
    "roller_null_mode",
    "body_to_world",
    "world_to_body",
    "inertia_matrix",
    "printed_m0",
    "derived_m",
    "kinetic_energy",
]
