"""Layer detection of thin materials with DenseTact optical tactile fingertips, as a LeRobot plugin.

Importing the package loads nothing else: the simulator (``lerobot_densetact.sim``) and the signal
processing (``lerobot_densetact.tactile``) are plain numpy/OpenCV and import neither torch nor LeRobot,
so simulator worker processes start light. The registration with LeRobot (robot, camera, teleoperator,
policy, and the fast reader of prepared datasets) happens in ``lerobot_robot_densetact``, the module that
LeRobot's plugin discovery imports; importing a subpackage (``lerobot_densetact.policies``, ...)
registers that part alone.
"""
