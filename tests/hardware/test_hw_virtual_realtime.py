"""The in-process virtual port on the real clock (what `parco run` uses) survives a busy host.

How many frames a loaded host skips, and so the achieved rate, depend on the machine: on the
real clock only load-independent facts are checked (no stop, every frame sent or skipped, the
step bound, never faster than the rate); the exact 100 Hz is checked on the fake clock."""
import numpy as np
import pytest

from hardware.api import stream_trajectory
from hardware.clock import FakeClock
from hardware.log import read_stream_log
from hardware.servo_map import load_servo_map
from retarget.robots import default_robot
from retarget.trajectory import JointTrajectory


def _stream(tmp_path, **kw):
    robot = default_robot()
    smap = load_servo_map(robot.servo_map_path)
    T = 20  # 0.95 s at 20 fps: 96 frames at 100 Hz
    q = np.zeros((T, len(smap.joint_names)))
    q[:, 0] = np.linspace(0.0, 0.3, T)
    traj = JointTrajectory(robot="parco_op3", model_hash="test", joint_names=smap.joint_names, q=q,
                           base_pos=np.zeros((T, 3)), base_quat=np.tile([1.0, 0, 0, 0], (T, 1)), fps=20.0)
    summary = stream_trajectory(traj, robot.servo_map_path, port="virtual", force=True,
                                log_path=tmp_path / "log.jsonl", **kw)
    _, recs, _ = read_stream_log(tmp_path / "log.jsonl")
    step = np.floor([s.max_speed_rad_s * s.ticks_per_rad / 100 for s in smap.servos])
    cmd = np.array([r["cmd"] for r in recs])
    assert (np.abs(np.diff(cmd, axis=0)) <= step).all() and all(r["present"] is not None for r in recs)
    return summary


def test_realtime_virtual_stream_completes(tmp_path):
    summary = _stream(tmp_path, realtime=True)
    assert summary["stopped"] is None
    assert summary["frames_sent"] + summary["frames_skipped"] == summary["frames"] == 96
    assert summary["rate_hz"] <= 101   # late cycles skip frames; the loop never runs faster than its rate


def test_virtual_stream_rate_on_the_fake_clock(tmp_path):
    summary = _stream(tmp_path, clock=FakeClock())
    assert summary["stopped"] is None and summary["frames_sent"] == summary["frames"] == 96
    assert summary["overruns"] == 0 and summary["rate_hz"] == pytest.approx(100.0)
