"""``DynamixelBus``: the ``ServoBus`` over the DYNAMIXEL SDK (Protocol 2.0). The only SDK import.

SDK hazards handled here (see the reference notes on dynamixel-sdk 4.1):

* a failed ``GroupSyncRead`` makes ``getData`` return 0: the result code and
  ``isAvailable`` are checked for every ID, and a failure raises ``CommError``;
* status packets carry no instruction echo, so a reply that arrives after the timeout is
  taken as the answer to the next request: after every failed transaction the driver waits
  ``stale_wait_s`` (>= 2 x USB latency + the longest reply + margin), then flushes input;
* ``port.is_using`` stays True when a transaction raises (e.g. an unplugged adapter): every
  transaction resets it in ``finally``;
* register values come back unsigned: they are converted to two's complement by size;
* the SDK's packet timeout uses a fixed 16 ms latency and ``time.time()``: ``_PortHandler``
  uses the bus's ``latency_ms`` and the injected clock (so a fake clock makes timeouts free);
* the SDK's receive loop spins on a non-blocking read: on a real fd ``_PortHandler.readPort``
  waits in ``select`` (<= 0.5 ms) when nothing has arrived, freeing the CPU for other work;
* the SDK's receive loop reads, then checks the clock: a process descheduled between an empty
  read and the check (a loaded host) wakes after the deadline with the reply already in the
  input buffer, and the SDK reports "no status packet". ``_PortHandler.isPacketTimeout`` first
  reads the bytes that were waiting when it saw the deadline pass; later bytes do not extend it,
  so a missing reply still times out on time;
* a pseudo-terminal's far end is a program on this host (``parco bus emulate``), whose replies
  are as late as the OS schedules it: with ``latency_ms=None`` a pty gets ``PTY_LATENCY_MS``.

Open a fake: ``DynamixelBus("virtual", 2_000_000, serial_factory=wire.serial_factory(bus, clock), clock=clock)``.
"""
from __future__ import annotations

import errno
import re
import select
from pathlib import Path
from typing import Callable, Mapping, Sequence

import dynamixel_sdk as sdk
import numpy as np
from serial import SerialException

from hardware import protocol as P
from hardware.bus import (BusState, CommError, PortError, ServoNotResponding, ServoStatusError)
from hardware.clock import Clock, RealClock
from hardware.control_table import ITEMS, item

SDK_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)
STATE_ADDRESS = 224          # Indirect Data 1: [present position (4), hardware error (1), bus watchdog (1)]
STATE_LENGTH = 6
_STATE_SOURCES = (132, 133, 134, 135, 70, 98)


class _PortHandler(sdk.PortHandler):
    """PortHandler with an injectable serial constructor, clock and USB latency."""

    def __init__(self, port_name: str, clock: Clock, latency_ms: float, serial_factory: Callable | None):
        super().__init__(port_name)
        self.clock, self.latency_ms, self.serial_factory = clock, latency_ms, serial_factory
        self._arrived: int | None = None   # bytes waiting when the deadline was first seen past

    def setupPort(self, cflag_baud):  # noqa: N802 - SDK naming
        if self.serial_factory is None:
            return super().setupPort(cflag_baud)
        if self.is_open:
            self.closePort()
        self.ser = self.serial_factory(port=self.port_name, baudrate=self.baudrate)
        self.is_open = True
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True

    def readPort(self, length):  # noqa: N802
        """Like the SDK's, but when nothing has arrived block up to 0.5 ms in ``select`` instead of
        returning at once: the SDK's receive loop then stops burning a core while it waits."""
        data = self.ser.read(length)
        if self._arrived is not None:                  # past the deadline: use up what had arrived
            self._arrived = self._arrived - len(data) if data else 0
            return data
        if not data and self._fd is not None:
            select.select([self._fd], [], [], 0.0005)
            data = self.ser.read(length)
        return data

    @property
    def _fd(self) -> int | None:
        fileno = getattr(self.ser, "fileno", None)
        try:
            return fileno() if fileno is not None else None
        except (OSError, ValueError, AttributeError):
            return None

    def setPacketTimeout(self, packet_length):  # noqa: N802
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_ms + 2.0
        self._arrived = None

    def setPacketTimeoutMillis(self, msec):  # noqa: N802
        super().setPacketTimeoutMillis(msec)
        self._arrived = None

    def isPacketTimeout(self):  # noqa: N802
        """True once the deadline has passed and the bytes that had arrived by then are read.

        The SDK calls this right after a read that did not complete the packet. If this process
        was descheduled in between, the reply may have arrived meanwhile (before the deadline)
        and sit in the input buffer: those bytes, counted when the deadline is first seen, are
        read before a timeout is declared. Bytes arriving later do not extend the deadline, and a
        read that returns nothing ends the grace, so a missing reply times out as before.
        """
        if self.getTimeSinceStart() <= self.packet_timeout:
            return False
        if self._arrived is None:
            self._arrived = int(self.ser.in_waiting)
        if self._arrived > 0:
            return False
        self.packet_timeout = 0
        return True

    def getCurrentTime(self):  # noqa: N802 - milliseconds, as the SDK expects
        return self.clock.now() * 1000.0


PTY_LATENCY_MS = 50.0
"""Latency assumed for a pseudo-terminal [ms] (SDK timeout about 102 ms): its far end is a program on
this host, e.g. ``parco bus emulate``, late by however long the OS leaves it unscheduled. 20-servo
sync read round trip on 2 cores, 3000 reads: at load 3.9 median 2.6 ms, p99.9 8.6 ms, max 55 ms; on
an overloaded box (load 4.9, both cores saturated at normal priority) p99 30 ms, max 0.5 s, which
no fixed timeout covers: pass ``latency_ms`` to widen it."""


def is_pseudo_terminal(port: str) -> bool:
    """True for a pty slave: ``/dev/pts/N`` (Linux) or ``/dev/ttysNNN`` (macOS)."""
    path = Path(port).resolve()
    return path.parent == Path("/dev/pts") or re.fullmatch(r"/dev/ttys\d+", str(path)) is not None


def detect_latency_ms(port: str) -> float:
    """The FTDI latency timer of ``port`` from sysfs [ms]; ``PTY_LATENCY_MS`` for a pseudo-terminal;
    the SDK's 16 ms when unknown."""
    if is_pseudo_terminal(port):
        return PTY_LATENCY_MS
    name = Path(port).resolve().name
    path = Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer")
    try:
        return float(path.read_text().strip())
    except (OSError, ValueError):
        return 16.0


class DynamixelBus:
    """``ServoBus`` over dynamixel-sdk; see the module docstring for the hazards it handles.

    Args:
        port_name: device path (``/dev/ttyUSB0``, ``/dev/pts/N``) or any name with ``serial_factory``.
        baud: bit/s, one of ``SDK_BAUDS`` (up to 4 Mbps).
        joints: id -> joint name, for error messages.
        clock: time source for timeouts and the stale-reply wait (default ``RealClock``).
        latency_ms: USB latency timer [ms]; None reads it from sysfs (16 ms if unknown).
        serial_factory: replaces ``serial.Serial`` (the in-process virtual bus).
        tries: attempts for configuration transactions (the control loop never retries).
    """

    def __init__(self, port_name: str, baud: int = 2_000_000, *, joints: Mapping[int, str] | None = None,
                 clock: Clock | None = None, latency_ms: float | None = None,
                 serial_factory: Callable | None = None, tries: int = 3):
        if baud not in SDK_BAUDS:
            raise PortError(port_name, f"baud {baud} is not supported",
                            f"use one of {', '.join(map(str, SDK_BAUDS))} (the servos' Baud Rate register)")
        self.port_name, self.baud, self.tries = port_name, int(baud), tries
        self.joints = dict(joints or {})
        self.clock = clock or RealClock()
        self.latency_ms = detect_latency_ms(port_name) if latency_ms is None and serial_factory is None \
            else float(latency_ms or 0.0)
        self.port = _PortHandler(port_name, self.clock, self.latency_ms, serial_factory)
        self.ph = sdk.PacketHandler(2.0)
        self._goal_writer = sdk.GroupSyncWrite(self.port, self.ph, ITEMS["goal_position"].address, 4)
        self._state_reader = None
        self._state_ids: tuple[int, ...] = ()
        self.stale_flushes = 0

    # -- port -------------------------------------------------------------------------
    def open(self) -> None:
        try:
            ok = self.port.openPort() and self.port.setBaudRate(self.baud)
        except (SerialException, OSError) as exc:
            code = getattr(exc, "errno", None)
            if code == errno.ENOENT or (code is None and "No such file" in str(exc)):
                raise PortError(self.port_name, "no such device") from None
            if code in (errno.EACCES, errno.EPERM) or "ermission" in str(exc):
                raise PortError(self.port_name, "permission denied",
                                "add your user to the 'dialout' group (sudo usermod -aG dialout $USER, "
                                "then log in again) or fix the udev rule") from None
            if code == errno.EBUSY:
                raise PortError(self.port_name, "device busy", "another program holds the port; close it") from None
            raise PortError(self.port_name, f"cannot open ({exc})") from None
        if not ok:
            raise PortError(self.port_name, f"cannot set baud {self.baud}")

    def close(self) -> None:
        if self.port.is_open:
            try:
                self.port.closePort()
            except (SerialException, OSError):
                self.port.is_open = False

    def __enter__(self) -> "DynamixelBus":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def stale_wait_s(self) -> float:
        """Wait after a failed transaction before flushing: 2 x latency + 20-servo state reply + 1 ms."""
        return 2e-3 * self.latency_ms + P.wire_time_s(20 * (11 + STATE_LENGTH) * 2, self.baud) + 1e-3

    def _call(self, fn: Callable, *args):
        """Run one SDK transaction: reset ``is_using`` afterwards, map I/O errors to ``PortError``."""
        self.port.is_using = False
        try:
            return fn(*args)
        except (SerialException, OSError) as exc:
            raise PortError(self.port_name, f"I/O failed ({exc})",
                            "the adapter was unplugged or lost power; reconnect it") from None
        finally:
            self.port.is_using = False

    def _flush_stale(self) -> None:
        self.stale_flushes += 1
        self.clock.sleep(self.stale_wait_s)
        self._call(self.port.clearPort)

    def _who(self, servo_id: int) -> str | None:
        return self.joints.get(servo_id)

    def _txrx(self, servo_id: int, what: str, fn: Callable, *args, tries: int | None = None):
        """Retry a unicast transaction; returns the SDK tuple minus (result, error) checks."""
        tries = self.tries if tries is None else tries
        last = ""
        for _ in range(max(1, tries)):
            out = self._call(fn, *args)
            result, error = out[-2], out[-1]
            if result == sdk.COMM_SUCCESS:
                if error & 0x7F:
                    raise ServoStatusError(servo_id, self._who(servo_id), what,
                                           P.ERROR_NAMES.get(error & 0x7F, f"error {error}"))
                return out
            last = self.ph.getTxRxResult(result)
            self._flush_stale()
        raise ServoNotResponding(servo_id, self._who(servo_id), self.port_name, max(1, tries), last)

    # -- unicast ----------------------------------------------------------------------
    def ping(self, servo_id: int, tries: int | None = None) -> int:
        model, _, _ = self._txrx(servo_id, "ping", self.ph.ping, self.port, servo_id, tries=tries)
        return int(model)

    def scan(self) -> dict[int, int]:
        found, result = self._call(self.ph.broadcastPing, self.port)
        if result not in (sdk.COMM_SUCCESS, sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
            raise CommError(self.port_name, "broadcast ping", self.ph.getTxRxResult(result))
        return {int(i): int(v[0]) for i, v in sorted(found.items())}

    def read(self, servo_id: int, name: str) -> int:
        it = item(name)
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[it.size]
        value, _, _ = self._txrx(servo_id, f"read {name}", fn, self.port, servo_id, it.address)
        return P.to_signed(value, it.size) if it.signed else int(value)

    def write(self, servo_id: int, name: str, value: int, *, verify: bool = True) -> None:
        it = item(name)
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}[it.size]
        raw = int(value) & ((1 << (8 * it.size)) - 1)
        self._txrx(servo_id, f"write {name} = {value}", fn, self.port, servo_id, it.address, raw)
        if verify and it.name != "torque_enable":
            got = self.read(servo_id, name)
            if got != int(value):
                raise ServoStatusError(servo_id, self._who(servo_id), f"write {name} = {value}",
                                       f"read back {got}")

    def reboot(self, servo_id: int) -> None:
        self._txrx(servo_id, "reboot", self.ph.reboot, self.port, servo_id)

    # -- configuration ----------------------------------------------------------------
    def set_torque(self, ids: Sequence[int], on: bool) -> None:
        for i in ids:
            self.write(i, "torque_enable", int(on))
            if on and self.read(i, "torque_enable") != 1:
                err = self.read(i, "hardware_error_status")
                raise ServoStatusError(i, self._who(i), "torque on",
                                       f"torque stayed off (hardware error status 0x{err:02X}); reboot the servo")

    def torque_off_all(self, ids: Sequence[int]) -> None:
        writer = sdk.GroupSyncWrite(self.port, self.ph, ITEMS["torque_enable"].address, 1)
        for i in ids:
            writer.addParam(int(i), [0])
        self._call(writer.txPacket)

    def set_operating_mode(self, ids: Sequence[int], mode: int) -> None:
        for i in ids:
            self.write(i, "operating_mode", mode)

    def set_return_delay(self, ids: Sequence[int], value: int) -> None:
        for i in ids:
            self.write(i, "return_delay_time", value)

    def set_profile(self, ids: Sequence[int], velocity: int, acceleration: int) -> None:
        for i in ids:
            self.write(i, "profile_acceleration", acceleration)
            self.write(i, "profile_velocity", velocity)

    def set_position_limits(self, servo_id: int, min_ticks: int, max_ticks: int) -> None:
        self.write(servo_id, "min_position_limit", min_ticks)
        self.write(servo_id, "max_position_limit", max_ticks)

    def set_bus_watchdog(self, ids: Sequence[int], value_20ms: int) -> None:
        for i in ids:
            self.write(i, "bus_watchdog", value_20ms)

    def setup_state_read(self, ids: Sequence[int]) -> None:
        for i in ids:
            for n, src in enumerate(_STATE_SOURCES):
                self.write(i, f"indirect_address_{n + 1}", src)
        self._state_reader = sdk.GroupSyncRead(self.port, self.ph, STATE_ADDRESS, STATE_LENGTH)
        for i in ids:
            self._state_reader.addParam(int(i))
        self._state_ids = tuple(int(i) for i in ids)

    # -- streaming (no retries: a failure is reported at once) -------------------------
    def sync_write_goal(self, ids: Sequence[int], ticks: Sequence[int]) -> None:
        w = self._goal_writer
        for i, t in zip(ids, ticks):
            data = list((int(t) & 0xFFFFFFFF).to_bytes(4, "little"))
            if not w.changeParam(int(i), data):
                w.addParam(int(i), data)
        result = self._call(w.txPacket)
        if result != sdk.COMM_SUCCESS:
            raise CommError(self.port_name, "sync write of goal positions", self.ph.getTxRxResult(result))

    def sync_read_state(self, ids: Sequence[int]) -> BusState:
        if self._state_reader is None or tuple(int(i) for i in ids) != self._state_ids:
            raise CommError(self.port_name, "sync read", "state read not set up for these ids "
                            "(call setup_state_read first)")
        r = self._state_reader
        result = self._call(r.txRxPacket)
        missing = [i for i in ids if not r.isAvailable(i, STATE_ADDRESS, STATE_LENGTH)]
        if result != sdk.COMM_SUCCESS or missing:
            self._flush_stale()
            raise CommError(self.port_name, "sync read of present position", self.ph.getTxRxResult(result),
                            missing if result == sdk.COMM_SUCCESS else ())
        pos = np.array([P.to_signed(r.getData(i, STATE_ADDRESS, 4), 4) for i in ids], dtype=np.int64)
        hw = np.array([r.getData(i, STATE_ADDRESS + 4, 1) for i in ids], dtype=np.int64)
        wd = np.array([P.to_signed(r.getData(i, STATE_ADDRESS + 5, 1), 1) for i in ids], dtype=np.int64)
        return BusState(pos, hw, wd)

    def find_unresponsive(self, ids: Sequence[int]) -> list[int]:
        """IDs that do not answer a single ping (diagnosis after a failure, not for the loop)."""
        bad = []
        for i in ids:
            try:
                self.ping(i, tries=1)
            except ServoNotResponding:
                bad.append(int(i))
        return bad
