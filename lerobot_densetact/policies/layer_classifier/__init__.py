"""The layer classifier policy (``--policy.type=layer_classifier``)."""

from .configuration_layer_classifier import LayerClassifierConfig
from .modeling_layer_classifier import LayerClassifierPolicy
from .optim import PeriodicResetAdamConfig
from .processor_layer_classifier import make_layer_classifier_pre_post_processors

__all__ = [
    "LayerClassifierConfig",
    "LayerClassifierPolicy",
    "PeriodicResetAdamConfig",
    "make_layer_classifier_pre_post_processors",
]
