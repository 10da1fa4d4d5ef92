"""The control-table state of one simulated Dynamixel XL330-M288-T.

A :class:`SimMotor` holds what the real motor's control table exposes (plain attributes a virtual bus can
read and write) plus the joint's hidden physical state, which :class:`~lerobot_densetact.sim.world.World`
advances. Position units are the motor's: 4096 ticks a turn, 2048 ticks = joint angle 0 rad.
"""

from __future__ import annotations

import math

TICKS_PER_TURN = 4096
CENTER_TICKS = 2048
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_TURN
VELOCITY_UNIT_RAD_S = 0.229 * 2.0 * math.pi / 60.0  # Present_Velocity unit: 0.229 rev/min

# Operating modes of the X series (Operating_Mode, address 11).
MODE_CURRENT = 0
MODE_VELOCITY = 1
MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
MODE_CURRENT_POSITION = 5
MODE_PWM = 16


def rad_to_ticks(angle_rad: float) -> int:
    """Joint angle (rad) to the nearest position in ticks."""
    return int(round(angle_rad / RAD_PER_TICK)) + CENTER_TICKS


def ticks_to_rad(ticks: float) -> float:
    """Position in ticks to the joint angle (rad)."""
    return (ticks - CENTER_TICKS) * RAD_PER_TICK


class SimMotor:
    """Control table of one XL330-M288-T (factory values at construction) and its joint's state.

    Writable: ``goal_position`` (ticks), ``torque_enabled``, ``operating_mode``, ``position_p_gain``,
    ``position_i_gain``, ``position_d_gain``, ``current_limit`` (mA), ``goal_current`` (mA).
    Read-only: ``present_position`` (ticks, quantised), ``present_velocity`` (0.229 rev/min units),
    ``present_current`` (mA, signed).

    Simulated modes: 5 (current-based position: the position PID's output, a current, is limited to
    ``min(goal_current, current_limit)``), 3 and 4 (position: the same law limited by ``current_limit``
    only) and 0 (current: ``goal_current`` limited by ``current_limit``). Modes 1 (velocity) and 16 (PWM)
    are not simulated: the joint is then limp, as with torque off.
    """

    def __init__(self, motor_id: int, angle_rad: float = 0.0) -> None:
        self.id = motor_id
        # Factory control table of the XL330-M288-T.
        self.torque_enabled: bool = False
        self.operating_mode: int = MODE_POSITION
        self.position_p_gain: int = 400
        self.position_i_gain: int = 0
        self.position_d_gain: int = 0
        self.current_limit: int = 1750
        self.goal_current: int = 1750
        # Hidden physical state (the world advances it).
        self.angle_rad: float = float(angle_rad)
        self.velocity_rad_s: float = 0.0
        self.current_ma: float = 0.0
        self.integral_ma: float = 0.0
        self.goal_position: int = rad_to_ticks(angle_rad)

    @property
    def present_position(self) -> int:
        return int(round(self.angle_rad / RAD_PER_TICK)) + CENTER_TICKS

    @property
    def present_velocity(self) -> int:
        return int(round(self.velocity_rad_s / VELOCITY_UNIT_RAD_S))

    @property
    def present_current(self) -> int:
        return int(round(self.current_ma))

    def __repr__(self) -> str:
        return (
            f"SimMotor(id={self.id}, torque={self.torque_enabled}, mode={self.operating_mode}, "
            f"goal={self.goal_position}, present={self.present_position}, current={self.present_current} mA)"
        )
