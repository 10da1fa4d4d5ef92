"""Physical simulator of the DenseTact gripper: motors, gels, sheet stack and camera images.

Plain numpy/OpenCV, no LeRobot imports. See ``docs/simulator.md``.
"""

from .materials import MATERIALS, MAX_LAYERS, Material, TrialParams, sample_params
from .motor import SimMotor, rad_to_ticks, ticks_to_rad
from .trial import PHASE_NAMES, Trial, simulate_trial
from .world import CLOSE_TARGET_RAD, OPEN_POSE_RAD, World

__all__ = [
    "CLOSE_TARGET_RAD",
    "MATERIALS",
    "MAX_LAYERS",
    "OPEN_POSE_RAD",
    "PHASE_NAMES",
    "Material",
    "SimMotor",
    "Trial",
    "TrialParams",
    "World",
    "rad_to_ticks",
    "sample_params",
    "simulate_trial",
    "ticks_to_rad",
]
