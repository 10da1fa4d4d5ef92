"""A Dynamixel Protocol 2.0 bus made of simulated XL330-M288 motors, served on a pseudo-terminal.

The point is that the robot's real driver stack runs unchanged against the simulator (LeRobot 0.6's
``DynamixelMotorsBus`` over ROBOTIS' SDK and pyserial, or 0.7's ``SerialMotorsBus`` over rustypot): it
opens ``/dev/pts/N`` like any USB serial adapter and exchanges real instruction and status packets, byte
stuffing and CRCs included. The motors' state lives in :class:`~lerobot_densetact.sim.world.SimMotor` objects
of the simulated world; this module only maps control-table addresses onto them.

Like a real bus, a motor answers only at its own baud rate, silently ignores packets with a bad CRC, and
rejects writes to EEPROM while its torque is on.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import select
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable, Sequence
from typing import Any

logger = logging.getLogger(__name__)

# Instructions and status errors of Protocol 2.0 (ROBOTIS e-Manual, "Protocol 2.0").
PING, READ, WRITE, REBOOT, SYNC_READ, SYNC_WRITE, BULK_READ, BULK_WRITE = (
    0x01,
    0x02,
    0x03,
    0x08,
    0x82,
    0x83,
    0x92,
    0x93,
)
STATUS = 0x55
BROADCAST_ID = 0xFE
DRAIN_ID = 0xFD  # reserved by Protocol 2.0, so never a motor: the bus's own marker (see `drain`)
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 2, 3, 4, 5, 6, 7
HEADER = b"\xff\xff\xfd\x00"

XL330_M288_MODEL_NUMBER = 1200
XL330_FIRMWARE = 46
EEPROM_END = 64  # addresses below this are EEPROM: writable only with torque off
BAUD_RATES = {0: 9_600, 1: 57_600, 2: 115_200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000}

# name: (address, size, signed, factory value). From the XL330-M288 e-Manual control table.
REGISTERS: dict[str, tuple[int, int, bool, int]] = {
    "Model_Number": (0, 2, False, XL330_M288_MODEL_NUMBER),
    "Firmware_Version": (6, 1, False, XL330_FIRMWARE),
    "ID": (7, 1, False, 1),
    "Baud_Rate": (8, 1, False, 1),
    "Return_Delay_Time": (9, 1, False, 250),
    "Drive_Mode": (10, 1, False, 0),
    "Operating_Mode": (11, 1, False, 3),
    "Homing_Offset": (20, 4, True, 0),
    "Moving_Threshold": (24, 4, False, 10),
    "Temperature_Limit": (31, 1, False, 70),
    "Max_Voltage_Limit": (32, 2, False, 70),
    "Min_Voltage_Limit": (34, 2, False, 35),
    "PWM_Limit": (36, 2, False, 885),
    "Current_Limit": (38, 2, False, 1750),
    "Velocity_Limit": (44, 4, False, 445),
    "Max_Position_Limit": (48, 4, False, 4095),
    "Min_Position_Limit": (52, 4, False, 0),
    "Shutdown": (63, 1, False, 52),
    "Torque_Enable": (64, 1, False, 0),
    "LED": (65, 1, False, 0),
    "Status_Return_Level": (68, 1, False, 2),
    "Hardware_Error_Status": (70, 1, False, 0),
    "Velocity_I_Gain": (76, 2, False, 1600),
    "Velocity_P_Gain": (78, 2, False, 180),
    "Position_D_Gain": (80, 2, False, 0),
    "Position_I_Gain": (82, 2, False, 0),
    "Position_P_Gain": (84, 2, False, 400),
    "Goal_Current": (102, 2, True, 1750),
    "Goal_Velocity": (104, 4, True, 0),
    "Profile_Acceleration": (108, 4, False, 0),
    "Profile_Velocity": (112, 4, False, 0),
    "Goal_Position": (116, 4, True, 2048),
    "Moving": (122, 1, False, 0),
    "Present_PWM": (124, 2, True, 0),
    "Present_Current": (126, 2, True, 0),
    "Present_Velocity": (128, 4, True, 0),
    "Present_Position": (132, 4, True, 0),
    "Present_Input_Voltage": (144, 2, False, 50),
    "Present_Temperature": (146, 1, False, 30),
}
TABLE_SIZE = 147

# Registers whose value is the simulated motor's, not the table's. Positions go through the homing offset
# and drive mode exactly as the firmware applies them: Present = sign * actual + offset.
# Linux's struct termios2 (flags, line discipline, control characters, input and output speed) and the
# ioctl that reads it (_IOR('T', 0x2A, struct termios2) on x86 and the generic ABI, arm64 included).
_TERMIOS2 = struct.Struct("=4IB19s2I")
_TCGETS2 = (2 << 30) | (_TERMIOS2.size << 16) | (ord("T") << 8) | 0x2A

_MOTOR_FIELDS = {
    "Operating_Mode": "operating_mode",
    "Torque_Enable": "torque_enabled",
    "Position_P_Gain": "position_p_gain",
    "Position_I_Gain": "position_i_gain",
    "Position_D_Gain": "position_d_gain",
    "Current_Limit": "current_limit",
    "Goal_Current": "goal_current",
    "Present_Current": "present_current",
    "Present_Velocity": "present_velocity",
}


# The SDK allows a reply about 34 ms at 1 Mbps, an FTDI adapter's latency budget. This bus is a thread of
# the driver's own process and on a busy CPU can be scheduled later than that.
REPLY_TIMEOUT_MS = 250.0
# In lockstep, once the bus has answered everything it was sent, how long the driver still waits for the
# kernel to hand the reply over (the pty's worker thread) before it concludes that no motor answers.
DELIVERY_GRACE_S = 1.0
# rustypot (LeRobot 0.7's driver) takes one reply timeout, with no hook into its wait. In lockstep it gets the
# grace above instead of the SDK's wait while the bus serves: far above the scheduling delays seen under load
# (tens of ms), and as long as a silent bus takes to become an error on 0.6.
LOCKSTEP_REPLY_TIMEOUT_MS = 1000 * DELIVERY_GRACE_S
# A lockstep wait longer than this is logged (and goes on): a live bus that stays silent that long is a bug.
SLOW_REPLY_WARNING_S = 30.0


def fit_driver_timing(driver: Any, bus: VirtualDynamixelBus, lockstep: bool) -> None:
    """Give LeRobot's bus ``driver`` on ``bus`` the reply deadlines of the session's clock.

    LeRobot 0.6's driver is ROBOTIS' SDK (``driver.port_handler``): it gets :func:`allow_for_scheduling`,
    and in lockstep :func:`wait_for_the_bus`. 0.7's (rustypot) takes one timeout, read when the port opens.
    """
    port_handler = getattr(driver, "port_handler", None)
    if port_handler is None:
        driver.default_timeout = int(LOCKSTEP_REPLY_TIMEOUT_MS if lockstep else REPLY_TIMEOUT_MS)
        return
    allow_for_scheduling(port_handler)
    if lockstep:
        wait_for_the_bus(port_handler, bus)


def allow_for_scheduling(port_handler: Any) -> None:
    """Make a ROBOTIS SDK ``PortHandler`` on this bus wait :data:`REPLY_TIMEOUT_MS` for each reply.

    This is the wall-clock simulator's deadline (``lerobot-record``), where a reply is due in real time as
    on hardware; a lockstep session adds :func:`wait_for_the_bus`.
    """
    port_handler.setPacketTimeout = lambda _length: port_handler.setPacketTimeoutMillis(REPLY_TIMEOUT_MS)


def wait_for_the_bus(port_handler: Any, bus: VirtualDynamixelBus) -> None:
    """Lockstep: make a ROBOTIS SDK ``PortHandler`` wait for ``bus``'s replies however late they come.

    Simulated time stands still until the recorder advances it, so a reply that a busy machine delays is
    late only on the wall clock, and a deadline there would turn load into a lost run. The SDK's packet
    timeout then expires only when no reply can come: the bus thread is gone, or it has read and answered
    every byte sent to it, nothing waits to be read, and :data:`DELIVERY_GRACE_S` has passed (how an
    unplugged motor or a wrong baud rate still shows up as one). While it waits, the driver sleeps on the
    port instead of busy-waiting, which leaves the CPU (and Python's GIL) to the bus thread.
    """
    write_port, warned = port_handler.writePort, [None]

    def counted_write(packet):
        written = write_port(packet)
        bus.note_sent(len(packet) if written is None else written)
        return written

    def is_packet_timeout() -> bool:
        if port_handler.getTimeSinceStart() <= port_handler.packet_timeout:
            return _sleep_on(port_handler)
        if bus.alive() and (bus.quiet_s() < DELIVERY_GRACE_S or port_handler.getBytesAvailable()):
            waited_s = port_handler.getTimeSinceStart() / 1000
            if waited_s > SLOW_REPLY_WARNING_S and warned[0] != port_handler.packet_start_time:
                warned[0] = port_handler.packet_start_time
                logger.warning(
                    f"Waited {waited_s:.0f} s for the simulated motors (lockstep: no deadline); {bus.describe()}"
                )
            return _sleep_on(port_handler)
        port_handler.packet_timeout = (
            0  # as the SDK's own: the reads that follow in this transaction fail too
        )
        return True

    port_handler.writePort = counted_write
    port_handler.isPacketTimeout = is_packet_timeout


def _sleep_on(port_handler: Any, timeout_s: float = 0.002) -> bool:
    """Wait until the port has bytes to read (at most ``timeout_s``) without holding the CPU or the GIL."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        if not port_handler.getBytesAvailable():
            select.select([port_handler.ser.fileno()], [], [], timeout_s)
    return False


def leave_realtime_scheduling() -> None:
    """Put the calling thread back on the normal scheduler if something made it real-time.

    SVT-AV1, LeRobot's AV1 encoder, switches the thread that opens an encoder to SCHED_FIFO at top priority
    whenever it may (as root), and the thread's new threads and child processes inherit that. A real-time
    thread that busy-waits for a bus reply, as the ROBOTIS SDK does, then starves this bus's thread and the
    kernel's pty worker on a small machine, and no reply arrives: "no motor found".
    """
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16 with polynomial 0x8005, as Protocol 2.0 specifies."""
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD inside a packet body, so that it cannot pass for a header."""
    return body.replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")


def unstuff(body: bytes) -> bytes:
    return body.replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


def status_packet(motor_id: int, error: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([STATUS, error]) + params)
    packet = HEADER + bytes([motor_id]) + (len(body) + 2).to_bytes(2, "little") + body
    return packet + crc16(packet).to_bytes(2, "little")


def instruction_packet(motor_id: int, instruction: int, params: bytes = b"") -> bytes:
    """Build an instruction packet (the tests use it to talk to the bus without the SDK)."""
    body = stuff(bytes([instruction]) + params)
    packet = HEADER + bytes([motor_id]) + (len(body) + 2).to_bytes(2, "little") + body
    return packet + crc16(packet).to_bytes(2, "little")


class VirtualXL330:
    """The control table of one XL330-M288, backed by a simulated motor for its live registers.

    ``motor`` is any object with the attributes of :class:`~lerobot_densetact.sim.world.SimMotor`.
    """

    def __init__(self, motor: Any, motor_id: int):
        self.motor = motor
        self.memory = bytearray(TABLE_SIZE)
        for addr, size, signed, value in REGISTERS.values():
            self.memory[addr : addr + size] = value.to_bytes(size, "little", signed=signed)
        self._store("ID", motor_id)
        self.motor.goal_position = int(self.motor.present_position)

    @property
    def id(self) -> int:
        return self.memory[REGISTERS["ID"][0]]

    @property
    def baudrate(self) -> int:
        return BAUD_RATES.get(self.memory[REGISTERS["Baud_Rate"][0]], 0)

    def _stored(self, name: str) -> int:
        addr, size, signed, _ = REGISTERS[name]
        return int.from_bytes(self.memory[addr : addr + size], "little", signed=signed)

    def _store(self, name: str, value: int) -> None:
        addr, size, signed, _ = REGISTERS[name]
        self.memory[addr : addr + size] = int(value).to_bytes(size, "little", signed=signed)

    def _sign(self) -> int:
        return -1 if self._stored("Drive_Mode") & 1 else 1

    def _refresh(self) -> None:
        """Copy the simulated motor's live values into the table before a read."""
        offset, sign, m = self._stored("Homing_Offset"), self._sign(), self.motor
        self._store("Present_Position", sign * int(m.present_position) + offset)
        self._store("Goal_Position", sign * int(m.goal_position) + offset)
        self._store("Present_Velocity", sign * int(m.present_velocity))
        self._store("Present_Current", sign * int(m.present_current))
        for name, attr in _MOTOR_FIELDS.items():
            if name not in ("Present_Velocity", "Present_Current"):
                self._store(name, int(getattr(m, attr)))
        self._store("Moving", int(abs(int(m.present_velocity)) > self._stored("Moving_Threshold")))

    @property
    def alert(self) -> int:
        """The status packets' alert bit, set while a hardware error is latched."""
        return 0x80 if self._stored("Hardware_Error_Status") else 0

    def fault(self, bits: int) -> None:
        """Latch a hardware error (bit 5 overload, 2 overheating, 4 electrical shock, 0 input voltage).
        Like the firmware with its factory Shutdown mask, the motor then drops its torque until rebooted."""
        self._store("Hardware_Error_Status", bits)
        if bits & self._stored("Shutdown"):
            self.motor.torque_enabled = False

    def read(self, addr: int, length: int) -> tuple[int, bytes]:
        if addr < 0 or length < 0 or addr + length > TABLE_SIZE:
            return ERR_DATA_RANGE, b""
        self._refresh()
        return 0, bytes(self.memory[addr : addr + length])

    def write(self, addr: int, data: bytes) -> int:
        """Write ``data`` at ``addr``; return a status error code (0 on success)."""
        if addr < 0 or addr + len(data) > TABLE_SIZE:
            return ERR_DATA_RANGE
        if addr < EEPROM_END and self.motor.torque_enabled:
            return ERR_ACCESS
        if self.alert and addr <= REGISTERS["Torque_Enable"][0] < addr + len(data):
            return ERR_ACCESS  # a latched error keeps the torque off until a reboot
        staged = bytearray(self.memory)
        staged[addr : addr + len(data)] = data
        touched = [
            name
            for name, (r_addr, r_size, _, _) in REGISTERS.items()
            if r_addr < addr + len(data) and addr < r_addr + r_size
        ]
        for name in touched:
            r_addr, r_size, signed, _ = REGISTERS[name]
            value = int.from_bytes(staged[r_addr : r_addr + r_size], "little", signed=signed)
            error = self._check(name, value)
            if error:
                return error
        self.memory = staged
        for name in touched:
            self._apply(name, self._stored(name))
        return 0

    def _check(self, name: str, value: int) -> int:
        if name in ("Model_Number", "Firmware_Version") or name.startswith("Present_") or name == "Moving":
            return ERR_ACCESS
        if name == "ID" and not 0 <= value <= 252:
            return ERR_DATA_LIMIT
        if name == "Baud_Rate" and value not in BAUD_RATES:
            return ERR_DATA_LIMIT
        if name == "Operating_Mode" and value not in (0, 1, 3, 4, 5, 16):
            return ERR_DATA_LIMIT
        if name == "Goal_Position" and self._stored("Operating_Mode") in (3, 5):
            low, high = self._stored("Min_Position_Limit"), self._stored("Max_Position_Limit")
            if self._stored("Operating_Mode") == 3 and not low <= value <= high:
                return ERR_DATA_LIMIT
        if name == "Current_Limit" and not 0 <= value <= 1750:
            return ERR_DATA_LIMIT
        return 0

    def _apply(self, name: str, value: int) -> None:
        m = self.motor
        if name == "Goal_Position":
            m.goal_position = self._sign() * (value - self._stored("Homing_Offset"))
        elif name == "Torque_Enable":
            if value and not m.torque_enabled:
                # Like the firmware: enabling torque holds the present position until a new goal arrives.
                m.goal_position = int(m.present_position)
            m.torque_enabled = bool(value)
        elif name in _MOTOR_FIELDS and not name.startswith("Present_"):
            setattr(m, _MOTOR_FIELDS[name], value)


class VirtualDynamixelBus:
    """Serves Protocol 2.0 on the master side of a pseudo-terminal; the slave side is :attr:`port`.

    ``before_access`` is called (under the bus lock) before every packet is answered, so that the caller can
    bring the simulated world up to date with its clock; ``lock`` is shared with whoever else touches the
    motors (the frame source, the lockstep clock).
    """

    def __init__(
        self,
        motors: Sequence[Any],
        ids: Sequence[int] | None = None,
        before_access: Callable[[], None] | None = None,
        lock: threading.RLock | None = None,
    ):
        ids = list(ids) if ids is not None else list(range(1, len(motors) + 1))
        self.devices = [VirtualXL330(m, i) for m, i in zip(motors, ids, strict=True)]
        self.before_access = before_access or (lambda: None)
        self.lock = lock or threading.RLock()
        self.packets_served = 0
        self.packets_unanswered = 0  # addressed to no listening motor (wrong ID, baud rate or unplugged)
        self.bad_packets = 0  # failed the CRC
        self.bytes_read = 0
        # Bytes known to have been sent to the bus (see `note_sent`) and those it has read and answered.
        self._count_lock = threading.Lock()
        self._bytes_sent = self._bytes_done = 0
        self._done_at = time.perf_counter()
        # Which motors are cabled to the board (indices into `devices`); None: all of them.
        self.plugged: set[int] | None = None
        # What a noisy line does to each reply on its way back (`lerobot_densetact.sim.faults`); None: nothing.
        self.line_fault: Callable[[bytes], bytes] | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._pulled = False
        self._drain_lock = threading.Lock()
        self._drained = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="virtual-dynamixel", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if not self._pulled:
            with contextlib.suppress(OSError):
                os.close(self._master)
        with contextlib.suppress(OSError):
            os.close(self._slave)

    def pull_cable(self) -> None:
        """The USB cable comes out: the board's side of the line is gone, so the driver's reads and writes
        on :attr:`port` fail with an I/O error, as on a USB serial device that disappears."""
        self._pulled = True
        self._stop.set()
        if threading.current_thread() is not self._thread:  # else the thread closes it on its way out
            self._thread.join(timeout=2.0)

    def describe(self) -> str:
        """What the bus has seen, for error messages when the driver finds no motor."""
        bauds = sorted({d.baudrate for d in self.devices})
        try:
            host = f"{self._host_baudrate()} baud"
        except (OSError, termios.error) as e:  # the cable is pulled: the driver's side cannot be read
            host = f"an unreadable baud rate ({e})"
        return (
            f"virtual bus on {self.port}: {self.bytes_read} bytes read, {self.packets_served} packets served, "
            f"{self.packets_unanswered} unanswered, {self.bad_packets} with a bad CRC, "
            f"{max(0, self._bytes_sent - self._bytes_done)} bytes sent not yet answered; driver at "
            f"{host}, motors at {bauds} baud with IDs {[d.id for d in self.devices]}, "
            f"plugged {self.plugged or 'all'}; bus thread {'alive' if self._thread.is_alive() else 'dead'}"
        )

    def alive(self) -> bool:
        """Whether the bus thread is serving (it answers, however late)."""
        return self._thread.is_alive() and not self._stop.is_set()

    def note_sent(self, count: int) -> None:
        """Count ``count`` bytes written to :attr:`port` for the bus (see :meth:`quiet_s`)."""
        with self._count_lock:
            self._bytes_sent += count

    def quiet_s(self) -> float:
        """Seconds since the bus answered the last of the bytes noted as sent to it; 0 while it owes any."""
        with self._count_lock:
            if self._bytes_done < self._bytes_sent:
                return 0.0
            return time.perf_counter() - self._done_at

    def _host_baudrate(self) -> int:
        """The baud rate the driver configured on its side of the line.

        pyserial (LeRobot 0.6's driver) sets a standard rate with termios; rustypot (0.7's) sets any rate
        through Linux's ``termios2`` (``BOTHER`` and the rate itself), which plain termios cannot read.
        """
        speed = termios.tcgetattr(self._slave)[4]
        for name in dir(termios):
            if name.startswith("B") and name[1:].isdigit() and getattr(termios, name) == speed:
                return int(name[1:])
        try:
            raw = fcntl.ioctl(self._slave, _TCGETS2, bytes(_TERMIOS2.size))
        except OSError:
            return 0
        return _TERMIOS2.unpack(raw)[-1]  # c_ospeed

    def _serve(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
                self.bytes_read += len(chunk)
                buffer += chunk
            except OSError:  # EIO while no driver holds the line open: the bus stays up for the next one
                time.sleep(0.001)
                continue
            buffer = self._consume(buffer)
            with self._count_lock:
                self._bytes_done += len(chunk)
                self._done_at = time.perf_counter()
        if self._pulled:
            os.close(self._master)

    def drain(self) -> None:
        """Return once every byte the driver has written so far has been answered or applied.

        A sync write gets no reply, so without this a lockstep clock could step the world before the new
        goal positions reach the motors. The kernel hands pty bytes over asynchronously, so the bus sends
        itself a marker packet down the same line, behind the driver's bytes, and waits for it. Only a
        lockstep clock drains, and it has no deadline: the wait lasts as long as the bus thread serves,
        however busy the machine.
        """
        with self._drain_lock:
            self._drained.clear()
            marker = instruction_packet(DRAIN_ID, PING)
            os.write(self._slave, marker)
            self.note_sent(len(marker))
            start = time.perf_counter()
            warn_at = start + SLOW_REPLY_WARNING_S
            while not self._drained.wait(timeout=0.5):
                if not self.alive():
                    raise TimeoutError(f"the virtual Dynamixel bus stopped answering ({self.describe()})")
                if time.perf_counter() > warn_at:
                    warn_at += SLOW_REPLY_WARNING_S
                    logger.warning(
                        f"Waited {time.perf_counter() - start:.0f} s for the virtual bus to drain (lockstep: no "
                        f"deadline); {self.describe()}"
                    )

    def drop_unread_replies(self) -> None:
        """Answer what the driver has sent, then throw away the replies it has not read.

        After a transaction timed out, its late reply would be taken for the next transaction's: neither
        ROBOTIS' SDK nor rustypot checks that a status packet answers the request just sent, so a late
        position reply read as ``Hardware_Error_Status`` shows up as a motor fault that never happened. A
        dead bus has nothing to answer; the driver's next try says so.
        """
        with contextlib.suppress(TimeoutError):
            self.drain()
        with contextlib.suppress(OSError, termios.error):
            termios.tcflush(self._slave, termios.TCIFLUSH)

    def _consume(self, buffer: bytes) -> bytes:
        """Answer every complete packet in ``buffer``; return what is left (an incomplete packet)."""
        while True:
            start = buffer.find(HEADER)
            if start < 0:
                return buffer[-3:]
            buffer = buffer[start:]
            if len(buffer) < 7:
                return buffer
            length = int.from_bytes(buffer[5:7], "little")
            if len(buffer) < 7 + length:
                return buffer
            packet, buffer = buffer[: 7 + length], buffer[7 + length :]
            if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "little"):
                self.bad_packets += 1
                continue  # a motor ignores a corrupted packet
            if packet[4] == DRAIN_ID:
                self._drained.set()
                continue
            try:
                reply = self._answer(packet[4], unstuff(packet[7:-2]))
            except Exception:  # one bad packet must not take the bus down; say why and go on
                logger.exception("The virtual Dynamixel bus failed to answer a packet")
                continue
            if reply and self.line_fault is not None:
                reply = self.line_fault(reply)
            if reply:
                os.write(self._master, reply)

    def _listening(self, motor_id: int | None = None) -> list[VirtualXL330]:
        baud = self._host_baudrate()
        return [
            d
            for i, d in enumerate(self.devices)
            if (self.plugged is None or i in self.plugged)
            and d.baudrate == baud
            and (motor_id is None or d.id == motor_id)
        ]

    def _answer(self, motor_id: int, body: bytes) -> bytes:
        instruction, params = body[0], body[1:]
        with self.lock:
            self.before_access()
            self.packets_served += 1
            if motor_id == BROADCAST_ID:
                return self._answer_broadcast(instruction, params)
            targets = self._listening(motor_id)
            if not targets:
                self.packets_unanswered += 1
                return b""
            device = targets[0]
            alert = device.alert
            if instruction == PING:
                pong = XL330_M288_MODEL_NUMBER.to_bytes(2, "little") + bytes([XL330_FIRMWARE])
                return status_packet(device.id, alert, pong)
            if instruction == READ and len(params) == 4:
                addr, length = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:], "little")
                error, data = device.read(addr, length)
                return status_packet(device.id, alert | error, data)
            if instruction == WRITE and len(params) >= 2:
                # The reply carries the ID the packet was sent to, even when the write changed it.
                error = device.write(int.from_bytes(params[:2], "little"), params[2:])
                return status_packet(motor_id, alert | error)
            if instruction == REBOOT:
                device.fault(0)
                return status_packet(device.id, 0)
            return status_packet(device.id, alert | ERR_INSTRUCTION)

    def _answer_broadcast(self, instruction: int, params: bytes) -> bytes:
        devices = sorted(self._listening(), key=lambda d: d.id)
        if instruction == PING:
            pong = XL330_M288_MODEL_NUMBER.to_bytes(2, "little") + bytes([XL330_FIRMWARE])
            return b"".join(status_packet(d.id, d.alert, pong) for d in devices)
        if instruction == SYNC_READ and len(params) >= 4:
            addr, length = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
            by_id = {d.id: d for d in devices}
            replies = []
            for motor_id in params[4:]:
                if motor_id in by_id:
                    error, data = by_id[motor_id].read(addr, length)
                    replies.append(status_packet(motor_id, by_id[motor_id].alert | error, data))
            return b"".join(replies)
        if instruction == SYNC_WRITE and len(params) >= 4:
            addr, length = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
            by_id = {d.id: d for d in devices}
            for offset in range(4, len(params) - length, length + 1):
                motor_id = params[offset]
                if motor_id in by_id:
                    by_id[motor_id].write(addr, params[offset + 1 : offset + 1 + length])
            return b""
        if instruction == WRITE and len(params) >= 2:
            for d in devices:
                d.write(int.from_bytes(params[:2], "little"), params[2:])
            return b""
        return b""
