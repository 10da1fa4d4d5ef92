"""The layer classifier as a streaming detector that a robot program or a downstream policy calls."""

from .layer_detector import LayerDetector, LayerEstimate, Settling

__all__ = ["LayerDetector", "LayerEstimate", "Settling"]
