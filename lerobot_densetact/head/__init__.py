"""The head that downstream policies call: the layer probabilities as a processor step of any policy's
pipeline (``densetact_layer_probabilities``) and the ``layer_gate`` policy. Importing registers both with
LeRobot; the discovery shim does.
"""

from . import layer_gate  # noqa: F401  (registers --policy.type=layer_gate)
from .layer_probabilities import (
    LAYER_FEATURE,
    LAYER_NAMES,
    LAYER_STEP,
    DetectorFeed,
    LayerProbabilitiesStep,
    add_layer_step,
)

__all__ = [
    "LAYER_FEATURE",
    "LAYER_NAMES",
    "LAYER_STEP",
    "DetectorFeed",
    "LayerProbabilitiesStep",
    "add_layer_step",
]
