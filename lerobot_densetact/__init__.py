"""Layer detection of thin materials with DenseTact optical tactile fingertips, as a LeRobot plugin.

Importing the package registers its robot (``densetact_gripper``), camera (``densetact``), teleoperator
(``densetact_rub``) and policy (``layer_classifier``) with LeRobot; the ``lerobot_robot_densetact`` module
that LeRobot's plugin discovery imports does nothing else. It also gives prepared (flow) datasets a reader
that is 150 times faster than LeRobot's for their float arrays (see ``data.prepare.install_fast_reader``),
so that stock ``lerobot-train`` is not starved by its data loader.
"""

from . import cameras, policies, robots, teleoperators  # noqa: F401
from .data.prepare import install_fast_reader

install_fast_reader()
