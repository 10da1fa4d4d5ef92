"""Pre- and post-processing of the layer classifier: LeRobot's default pipeline.

``observation.state`` (joints, currents, wrench) is normalised to zero mean and unit variance with the
dataset's stats (training-episode stats: see ``replace_state_stats``); the flow features are declared
VISUAL with IDENTITY normalisation, because the model scales flow magnitude by a fixed number of pixels
(``flow_scale_px``), which keeps its meaning across datasets and flow methods.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_layer_classifier import LayerClassifierConfig


def make_layer_classifier_pre_post_processors(
    config: LayerClassifierConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats)
