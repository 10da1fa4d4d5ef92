"""Discovery shim: LeRobot imports distributions named ``lerobot_robot_*`` by that exact name."""

import lerobot_densetact  # noqa: F401
