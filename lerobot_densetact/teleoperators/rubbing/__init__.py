from .config_rubbing import DenseTactRubConfig
from .rubbing import DenseTactRub, trial_pose

__all__ = ["DenseTactRub", "DenseTactRubConfig", "trial_pose"]
