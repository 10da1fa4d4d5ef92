from .densetact_gripper import DenseTactGripper, DenseTactGripperConfig

__all__ = ["DenseTactGripper", "DenseTactGripperConfig"]
