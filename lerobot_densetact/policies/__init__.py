"""LeRobot policies of the project; importing registers them with ``PreTrainedConfig``."""

# layer_gate's import also registers the densetact_layer_probabilities processor step.
from . import layer_classifier, layer_gate  # noqa: F401
