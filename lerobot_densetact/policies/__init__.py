"""LeRobot policies of the project; importing registers them with ``PreTrainedConfig``. The ``layer_gate``
policy, which wraps another policy and the detector, sits above them in ``lerobot_densetact.head``."""

from . import layer_classifier  # noqa: F401
