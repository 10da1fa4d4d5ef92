"""Processor steps for any policy's pipeline; importing registers them with LeRobot's step registry."""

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
