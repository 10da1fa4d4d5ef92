from .densetact import DenseTactCamera, DenseTactCameraConfig

__all__ = ["DenseTactCamera", "DenseTactCameraConfig"]
