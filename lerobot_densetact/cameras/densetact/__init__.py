from .camera_densetact import DenseTactCamera, FrameSource
from .configuration_densetact import DenseTactCameraConfig

__all__ = ["DenseTactCamera", "DenseTactCameraConfig", "FrameSource"]
