"""LeRobot's Dynamixel driver, in either of the releases the plugin supports.

LeRobot 0.6 drives Dynamixel motors with ``DynamixelMotorsBus`` over ROBOTIS' Python SDK and pyserial. 0.7
replaced it with ``SerialMotorsBus`` over rustypot (Rust), and keeps ``DynamixelMotorsBus`` for one release
only, as a deprecated alias. The robot takes the class of the installed release. Register names, calibration
and the read and write calls are the same in both. Two things differ, and the functions here hide them:
- how a port is released without talking to the motors;
- how replies that came too late are thrown away.
"""

from __future__ import annotations

import termios
from typing import Any

try:
    from lerobot.motors import SerialMotorsBus as MotorsBus  # LeRobot 0.7
except ImportError:  # LeRobot 0.6
    from lerobot.motors.dynamixel import DynamixelMotorsBus as MotorsBus

__all__ = ["PORT_ERRORS", "MotorsBus", "close_port", "drop_late_replies"]

# What a serial port that went away raises: an OSError from the reads and writes of either driver, and from
# pyserial's flush (0.6's ``clearPort`` before the torque-off, :func:`drop_late_replies`) a termios.error,
# which is not an OSError.
PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error)

# Operating_Mode 5 of the X series: current-based position control, the position loop with a current limit
# (ROBOTIS e-Manual, XL330-M288, address 11).
CURRENT_BASED_POSITION = 5


def close_port(bus: Any) -> None:
    """Release the serial port without a word to the motors.

    This is for a motor with a latched fault, which refuses the torque-off write. It is also for a failed
    handshake: 0.6 leaves the port open after one, and 0.7 closes it.
    """
    if bus.is_connected:
        bus.disconnect(disable_torque=False)


def drop_late_replies(bus: Any) -> None:
    """Throw away the status packets that came after their transaction had timed out.

    Neither driver checks that a reply answers the request just sent, so a late one would be read as the
    next transaction's. The SDK's pyserial port can flush its input. rustypot offers no flush, so its port
    is closed and opened again, which the kernel's serial driver empties.
    """
    port_handler = getattr(bus, "port_handler", None)
    if port_handler is not None:
        port_handler.ser.reset_input_buffer()
    elif bus.is_connected:
        close_port(bus)
        bus.connect(handshake=False)
