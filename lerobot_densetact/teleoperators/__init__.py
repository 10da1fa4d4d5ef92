from .rubbing import DenseTactRub, DenseTactRubConfig

__all__ = ["DenseTactRub", "DenseTactRubConfig"]
