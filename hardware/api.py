"""``stream_trajectory``: the hardware stage's entry point (used by ``parco stream`` and ``parco run``).

``port="virtual"`` streams into the in-process byte-exact emulator (``hardware.emulator``)
through the unmodified SDK and a fake serial port; any other value is a serial device.
The balance report gate: a trajectory is streamed only with a passing ``BalanceReport``
(dict, object with ``to_dict()``, or a JSON path) unless ``force=True``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from hardware.bus import PortError
from hardware.clock import Clock, FakeClock, RealClock
from hardware.control_table import BAUD_INDEX
from hardware.dynamixel import DynamixelBus
from hardware.emulator import VirtualBus
from hardware.errors import HardwareError
from hardware.log import StreamLog
from hardware.servo_map import ServoMap, load_servo_map
from hardware.stream import StreamConfig, Streamer, plan_ticks
from hardware.wire import WireModel, serial_factory
from retarget.trajectory import JointTrajectory


class BalanceGateError(HardwareError):
    """The trajectory has no passing balance report and ``force`` was not given."""


def _report_dict(report: Any) -> dict | None:
    if report is None:
        return None
    if isinstance(report, dict):
        return report
    if hasattr(report, "to_dict"):
        return report.to_dict()
    path = Path(report)
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise BalanceGateError(f"{path}: cannot read the balance report ({exc.strerror}); "
                               f"run `parco check` to write one") from None
    except json.JSONDecodeError as exc:
        raise BalanceGateError(f"{path}: balance report is not JSON ({exc.msg} at line {exc.lineno})") from None


def check_balance_gate(traj: JointTrajectory, report: Any, force: bool) -> dict:
    """Refuse a missing, failing or mismatched report unless ``force``; returns what was decided."""
    rep = _report_dict(report)
    if rep is None:
        problem = "no balance report was given"
    elif rep.get("schema", "BalanceReport/1") != "BalanceReport/1":
        problem = f"the report has schema {rep.get('schema')!r}, expected 'BalanceReport/1'"
    elif not rep.get("passed", False):
        problem = f"the balance check failed ({rep.get('reason') or 'no reason given'})"
    else:
        h = rep.get("trajectory_hash") or rep.get("content_hash")
        problem = f"the report is for another trajectory (hash {h[:12]}...)" \
            if h and h != traj.content_hash() else ""
    if problem and not force:
        raise BalanceGateError(f"refusing to stream: {problem}; run `parco check traj.npz` and pass "
                               f"--report, or --force to stream anyway (the robot may fall)")
    return {"balance_passed": not problem, "balance_problem": problem or None, "forced": bool(problem and force)}


VIRTUAL_LATENCY_MS = 8.0  # host-side latency assumed for the in-process virtual port on a real clock [ms]


def _virtual_bus(smap: ServoMap, baud: int) -> VirtualBus:
    start = {s.id: float(np.clip(s.zero_offset_ticks, s.min_ticks, s.max_ticks)) for s in smap.servos}
    return VirtualBus(smap.ids, baud=baud, positions=start)


def stream_trajectory(traj: JointTrajectory | str | os.PathLike, servo_map_path: str | os.PathLike, *,
                      port: str = "virtual", baud: int = 2_000_000, report: Any = None, force: bool = False,
                      log_path: str | os.PathLike, clock: Clock | None = None, realtime: bool = True,
                      config: StreamConfig | None = None, emulator: VirtualBus | None = None,
                      wire: WireModel = WireModel(), latency_ms: float | None = None) -> dict:
    """Stream ``traj`` to the servos of ``servo_map_path``; returns the summary dict (JSON-able).

    ``clock`` defaults to ``RealClock`` when ``realtime`` else ``FakeClock`` (as fast as
    possible; meaningful only on the virtual port). ``emulator`` lets callers (tests) hand in
    the ``VirtualBus`` to inspect or inject faults into. Raises ``HardwareError`` subclasses,
    ``StreamStopped`` after a safe stop.
    """
    if not isinstance(traj, JointTrajectory):
        traj = JointTrajectory.load(traj)
    smap = load_servo_map(servo_map_path)
    if smap.robot and smap.robot != traj.robot:
        raise HardwareError(f"{smap.path}: servo map is for robot {smap.robot!r}, the trajectory for "
                            f"{traj.robot!r}; pass the servo map of the robot the trajectory was retargeted to")
    smap = smap.for_joints(traj.joint_names)
    gate = check_balance_gate(traj, report, force)
    # On the virtual port nothing physical is at risk: host stalls (a loaded CI box) are counted as
    # overruns but do not stop the stream, and the servos' watchdog is set to 2 s instead of 200 ms.
    cfg = config or (StreamConfig(overrun_limit=1_000_000, bus_watchdog_20ms=100) if port == "virtual"
                     else StreamConfig())
    clock = clock or (RealClock() if realtime else FakeClock())
    joints = {s.id: s.joint for s in smap.servos}
    if port == "virtual":
        emulator = emulator or _virtual_bus(smap, baud if baud in BAUD_INDEX else 2_000_000)
        # The in-process emulator's replies are due at their wire-model times, never late; what a loaded
        # machine delays is the host noticing them, and DynamixelBus reads replies that arrived while it
        # was descheduled instead of timing out. The 8 ms host latency (half the SDK's 16 ms default)
        # is slack in the SDK's packet timeout beyond the modelled wire time, as on an adapter with a
        # moderate latency timer (a 20-servo read at Return Delay 250 still fits). Free when on time.
        if latency_ms is None:
            latency_ms = VIRTUAL_LATENCY_MS if isinstance(clock, RealClock) else 0.0
        bus = DynamixelBus("virtual", baud, joints=joints, clock=clock, latency_ms=latency_ms,
                           serial_factory=serial_factory(emulator, clock, wire))
    else:
        if not os.path.exists(port):
            raise PortError(port, "no such device")
        bus = DynamixelBus(port, baud, joints=joints, clock=clock, latency_ms=latency_ms)
    plan = plan_ticks(smap, traj.q, traj.fps, cfg.rate_hz)
    header = {"robot": traj.robot, "joint_names": list(smap.joint_names), "ids": list(smap.ids),
              "rate_hz": cfg.rate_hz, "port": port, "baud": baud, "trajectory_hash": traj.content_hash(),
              "min_ticks": smap.min_ticks.tolist(), "max_ticks": smap.max_ticks.tolist(),
              "frames": int(len(plan)), "config": cfg.__dict__, **gate}
    with StreamLog(log_path, header) as log:
        streamer = Streamer(bus, smap, clock, cfg, log)
        summary: dict = {"port": port, "baud": baud, "log_path": str(log_path), "frames": int(len(plan)), **gate}
        try:
            bus.open()
            streamer.run(plan)
        except HardwareError:
            summary.update(streamer.result.summary())
            log.close(summary)
            raise
        finally:
            bus.close()
        summary.update(streamer.result.summary())
        log.close(summary)
    return summary
