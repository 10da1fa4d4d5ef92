"""LeRobot policies of the project; importing registers them with ``PreTrainedConfig``."""

from . import layer_classifier  # noqa: F401
