"""Layer detection of thin materials with DenseTact optical tactile fingertips, as a LeRobot plugin.

Importing the package registers its robot (``densetact_gripper``), camera (``densetact``), teleoperator
(``densetact_rub``) and policy (``layer_classifier``) with LeRobot; the ``lerobot_robot_densetact`` module
that LeRobot's plugin discovery imports does nothing else.
"""

from . import cameras, policies, robots, teleoperators  # noqa: F401
