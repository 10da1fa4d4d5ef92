"""The layer classifier as a streaming detector that a robot program or a downstream policy calls."""

from .change import Change, ChangeDetector
from .layer_detector import LayerDetector, LayerEstimate, Settling

__all__ = ["Change", "ChangeDetector", "LayerDetector", "LayerEstimate", "Settling"]
