"""Physical simulator of the DenseTact gripper: motors, gels, sheet stack and camera images.

Plain numpy/OpenCV, no LeRobot imports. See ``docs/simulator.md``.
"""

from .materials import MATERIALS, Material, TrialParams, sample_params
from .motor import SimMotor, rad_to_ticks, ticks_to_rad
from .trial import PHASE_NAMES, SimulatedTrial, simulate_trial
from .world import World

__all__ = [
    "MATERIALS",
    "PHASE_NAMES",
    "Material",
    "SimMotor",
    "SimulatedTrial",
    "TrialParams",
    "World",
    "rad_to_ticks",
    "sample_params",
    "simulate_trial",
    "ticks_to_rad",
]
