"""``DynamixelBus`` over the unmodified SDK on the in-process virtual bus: the SDK hazards and bad input."""
from __future__ import annotations

import errno
import os
import sys

import dynamixel_sdk as sdk
import pytest
from conftest import open_virtual
from serial import SerialException

from hardware import protocol as P
from hardware.bus import CommError, PortError, ServoNotResponding
from hardware.clock import FakeClock
from hardware.dynamixel import PTY_LATENCY_MS, DynamixelBus, detect_latency_ms, is_pseudo_terminal
from hardware.emulator import VirtualBus
from hardware.wire import FakeSerial, WireModel, serial_factory

IDS = [3, 7, 11]


def test_ping_scan_read_write_and_signed_values():
    vb, clock, bus = open_virtual(IDS)
    assert bus.ping(7) == 1020
    assert bus.scan() == {3: 1020, 7: 1020, 11: 1020}
    bus.write(3, "operating_mode", 4)                 # extended position: negative ticks are legal
    vb[3].position = -100.0
    vb[3].advance(clock.now() + 1e-3)
    assert bus.read(3, "present_position") == -100    # the SDK returns 0xFFFFFF9C; converted
    bus.setup_state_read(IDS)
    st = bus.sync_read_state(IDS)
    assert st.present_ticks.tolist() == [-100, 2048, 2048]
    assert st.hw_error.tolist() == [0, 0, 0] and st.watchdog.tolist() == [0, 0, 0]
    bus.write(7, "bus_watchdog", 0)
    bus.write(7, "goal_position", 2100)
    assert vb[7].peek("goal_position") == 2100


def test_failed_sync_read_raises_instead_of_reporting_zero():
    vb, clock, bus = open_virtual(IDS)
    bus.setup_state_read(IDS)
    vb.faults.silent.add(7)
    # the hazard: the SDK's own group read reports 0 for every servo after a failure
    reader = sdk.GroupSyncRead(bus.port, bus.ph, 132, 4)
    for i in IDS:
        reader.addParam(i)
    assert reader.txRxPacket() != sdk.COMM_SUCCESS
    assert reader.getData(3, 132, 4) == 0
    clock.advance(0.01)
    bus.port.clearPort()
    with pytest.raises(CommError, match="sync read of present position on virtual failed"):
        bus.sync_read_state(IDS)
    assert bus.find_unresponsive(IDS) == [7]
    vb.faults.silent.clear()
    vb.faults.corrupt_crc[11] = 1
    with pytest.raises(CommError):
        bus.sync_read_state(IDS)
    assert bus.sync_read_state(IDS).present_ticks.tolist() == [2048, 2048, 2048]


def _stale_setup(tries):
    clock = FakeClock()
    vb = VirtualBus(IDS)
    vb[3].write(116, (2500).to_bytes(4, "little"))    # goal 2500, present 2048 (torque off: no motion)
    bus = DynamixelBus("virtual", 2_000_000, clock=clock, latency_ms=4.0, tries=tries,
                       serial_factory=serial_factory(vb, clock, WireModel(usb_latency_s=0.004)))
    bus.open()
    return vb, clock, bus


def test_stale_reply_hazard_is_real_and_handled():
    vb, clock, bus = _stale_setup(tries=1)
    vb.faults.delay_s[3] = 0.007                       # reply arrives after the SDK's 10 ms timeout
    # raw SDK: the late Present Position reply is taken as the answer to the next read
    _, result, _ = bus.ph.read4ByteTxRx(bus.port, 3, 132)
    assert result == sdk.COMM_RX_TIMEOUT
    del vb.faults.delay_s[3]
    value, result, _ = bus.ph.read4ByteTxRx(bus.port, 3, 116)
    assert (result, value) == (sdk.COMM_SUCCESS, 2048)  # wrong: that is the present position
    # DynamixelBus waits out late replies and flushes after a failure
    vb, clock, bus = _stale_setup(tries=1)
    vb.faults.delay_s[3] = 0.007
    with pytest.raises(ServoNotResponding) as err:
        bus.read(3, "present_position")
    assert err.value.servo_id == 3 and err.value.tries == 1
    del vb.faults.delay_s[3]
    assert bus.read(3, "goal_position") == 2500
    assert bus.stale_flushes == 1


def test_in_use_flag_is_reset_after_an_exception():
    vb, clock, bus = open_virtual(IDS)
    vb.faults.disconnected = True
    with pytest.raises(SerialException):
        bus.ph.ping(bus.port, 3)                      # raw SDK raises mid-transaction...
    assert bus.port.is_using                          # ...and leaves the port "busy" forever
    assert bus.ph.ping(bus.port, 3)[1] == sdk.COMM_PORT_BUSY
    with pytest.raises(PortError, match="unplugged"):
        bus.ping(3)
    vb.faults.disconnected = False
    assert bus.ping(3) == 1020 and not bus.port.is_using


@pytest.mark.parametrize("baud", [1_000_000, 2_000_000, 4_000_000])
def test_cycle_time_matches_the_wire_model(baud):
    vb, clock, bus = open_virtual(list(range(1, 21)), baud=baud)
    ids = list(range(1, 21))
    bus.setup_state_read(ids)
    t0 = clock.now()
    for _ in range(10):
        bus.sync_write_goal(ids, [2048] * 20)
        bus.sync_read_state(ids)
    theory = P.wire_time_s((14 + 5 * 20) + (14 + 20) + 20 * (11 + 6), baud)
    assert (clock.now() - t0) / 10 == pytest.approx(theory, rel=0.01)


def test_unknown_port_and_unsupported_baud():
    with pytest.raises(PortError, match=r"/dev/ttyNOPE42: no such device; check the device path"):
        DynamixelBus("/dev/ttyNOPE42", 2_000_000).open()
    with pytest.raises(PortError, match="baud 1234 is not supported"):
        DynamixelBus("/dev/ttyUSB0", 1234)


def test_permission_denied_names_the_fix():
    def denied(**kwargs):
        raise SerialException(errno.EACCES, "could not open port /dev/ttyUSB0: [Errno 13] Permission denied")
    with pytest.raises(PortError, match="permission denied; add your user to the 'dialout' group"):
        DynamixelBus("/dev/ttyUSB0", 2_000_000, serial_factory=denied, clock=FakeClock()).open()


def test_wrong_baud_and_missing_id_say_what_to_check():
    vb, clock, bus = open_virtual(IDS, baud=1_000_000, host_baud=2_000_000)
    bus.joints = {3: "hip"}
    with pytest.raises(ServoNotResponding) as err:
        bus.ping(3)
    msg = str(err.value)
    assert "servo id 3 (joint 'hip') on virtual did not answer after 3 tries" in msg
    assert "baud" in msg and "parco bus scan --port virtual" in msg and "\n" not in msg
    vb, clock, bus = open_virtual(IDS)
    with pytest.raises(ServoNotResponding, match="servo id 5 "):
        bus.ping(5)


def test_torque_on_refused_while_hardware_error_latched_then_reboot_clears_it():
    from hardware.bus import ServoStatusError
    vb, clock, bus = open_virtual(IDS)
    vb[7].inject_hw_error(0x20)
    with pytest.raises(ServoStatusError, match=r"servo id 7 rejected torque on: torque stayed off \(hardware error "
                                               r"status 0x20\); reboot the servo"):
        bus.set_torque(IDS, True)
    assert vb[3].torque_on and not vb[7].torque_on     # the known order: 3 first, stopped at 7
    bus.reboot(7)
    assert bus.read(7, "hardware_error_status") == 0
    bus.set_torque([7], True)
    assert vb[7].torque_on


class StallingSerial(FakeSerial):
    """In-process port whose host is descheduled for ``stall_s`` right after its next empty read
    (what a loaded machine does to the SDK's receive loop between its read and its clock check)."""

    stall_s = 0.0

    def read(self, size=1):
        out = super().read(size)
        if not out and self.stall_s:
            self.clock.advance(self.stall_s)
            self.stall_s = 0.0
        return out


def _stalling_bus():
    """Replies come 4 ms after the request (USB latency), so the SDK's first read finds nothing."""
    clock, vb, ports = FakeClock(), VirtualBus(IDS), []

    def make(**kwargs):
        ports.append(StallingSerial(vb, clock, model=WireModel(usb_latency_s=0.004), **kwargs))
        return ports[-1]
    bus = DynamixelBus("virtual", 2_000_000, clock=clock, latency_ms=4.0, serial_factory=make)
    bus.open()
    bus.setup_state_read(IDS)
    return vb, clock, bus, ports[-1]


def test_replies_that_arrived_during_a_host_stall_are_read_not_timed_out():
    vb, clock, bus, ser = _stalling_bus()
    timeout_s = (2 * 4.0 + 2.0 + 5e-3 * (11 + 6) * len(IDS)) / 1e3
    ser.stall_s = 0.03                                  # the deadline passes while the replies arrive
    assert bus.sync_read_state(IDS).present_ticks.tolist() == [2048, 2048, 2048]
    ser.stall_s = 0.03
    assert bus.read(7, "present_position") == 2048
    assert bus.stale_flushes == 0
    # a reply that had not arrived when the deadline was seen still fails the read, and on time
    vb.faults.delay_s[11] = 0.02
    ser.stall_s = 0.008                                 # past the deadline: 3 and 7 waiting, 11 not yet
    with pytest.raises(CommError, match="There is no status packet"):
        bus.sync_read_state(IDS)
    del vb.faults.delay_s[11]
    # a silent servo still fails it, within one poll of the deadline (plus the stale-reply wait)
    vb.faults.silent.add(7)
    t0 = clock.now()
    with pytest.raises(CommError, match="There is no status packet"):
        bus.sync_read_state(IDS)
    assert clock.now() - t0 <= P.wire_time_s(14 + len(IDS), 2_000_000) + timeout_s + ser.poll_s + bus.stale_wait_s
    ser.stall_s = 0.03
    with pytest.raises(CommError, match="There is no status packet"):
        bus.sync_read_state(IDS)
    assert bus.stale_flushes == 3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux pty naming")
def test_a_pseudo_terminal_gets_the_virtual_latency(tmp_path):
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        assert is_pseudo_terminal(path) and detect_latency_ms(path) == PTY_LATENCY_MS
        bus = DynamixelBus(path, 2_000_000)
        assert bus.latency_ms == PTY_LATENCY_MS
    finally:
        os.close(master)
        os.close(slave)
    assert not is_pseudo_terminal(str(tmp_path / "ttyUSB0")) and detect_latency_ms(str(tmp_path / "ttyUSB0")) == 16.0
