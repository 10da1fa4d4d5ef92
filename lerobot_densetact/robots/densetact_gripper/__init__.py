from .config_densetact_gripper import DenseTactGripperConfig, DenseTactSimConfig
from .densetact_gripper import DenseTactGripper

__all__ = ["DenseTactGripper", "DenseTactGripperConfig", "DenseTactSimConfig"]
