"""Quality checks detect what they claim: self-collision, penetration, limit and speed violations."""
from __future__ import annotations

import numpy as np
import pytest

from retarget.quality import self_collisions, summarize, verdict
from retarget.robot_model import load_robot
from retarget.robots import default_robot
from retarget.trajectory import JointTrajectory


@pytest.fixture(scope="module")
def rob():
    return load_robot(default_robot())


def _traj(rob, q, z=0.3095):
    T = len(q)
    return JointTrajectory(rob.name, rob.model_hash, rob.joint_names, q, np.tile([0.0, 0.0, z], (T, 1)),
                           np.tile([1.0, 0, 0, 0], (T, 1)), 20.0)


def test_standing_still_is_clean(rob):
    s = summarize(_traj(rob, np.zeros((10, rob.n))), rob)
    assert s["self_collisions"] == 0 and s["joint_limit_violations"] == 0 and s["speed_violations"] == 0
    assert s["penetration_max_mm"] < 1.0 and s["skate_mm_per_frame"]["max"] < 1e-6
    assert s["verdict"].startswith("PASS")


def test_crossed_legs_are_a_self_collision(rob):
    q = np.zeros((3, rob.n))
    names = list(rob.joint_names)
    q[:, names.index("l_hip_roll")] = 0.3            # both legs adducted: the feet overlap
    q[:, names.index("r_hip_roll")] = -0.3
    total, frames = self_collisions(rob, _traj(rob, q))
    assert total > 0 and frames == 3


def test_penetration_limits_and_speed_fail_the_verdict(rob):
    q = np.zeros((6, rob.n))
    names = list(rob.joint_names)
    q[3:, names.index("l_knee")] = 0.5                # a 0.5 rad jump in one frame: 10 rad/s
    q[5, names.index("head_pan")] = 2.0               # beyond the 1.6 rad limit
    s = summarize(_traj(rob, q, z=0.3095 - 0.01), rob)  # 10 mm into the floor
    assert s["penetration_max_mm"] > 9.0 and s["penetration_frames_over_5mm"] == 6
    assert s["joint_limit_violations"] == 1
    assert s["speed_violations"] >= 1
    assert s["verdict"].startswith("FAIL") and "penetration_max_mm" in s["verdict"]
    assert verdict({"failed_frames": 0}).startswith("PASS")


def test_replanned_path_judges_the_pose_and_reports_the_path_deviation(rob):
    from retarget.quality import _fk_frames

    q = np.zeros((8, rob.n))
    q[:, list(rob.joint_names).index("l_el")] = np.linspace(0.0, 0.8, 8)   # some arm motion
    traj = _traj(rob, q)
    kp = _fk_frames(rob, traj)[0]
    behind = kp + np.array([0.2, 0.0, 0.0])                 # the human is 20 cm ahead, same pose
    scored = JointTrajectory(rob.name, rob.model_hash, rob.joint_names, q, traj.base_pos, traj.base_quat,
                             20.0, reference=behind, reference_names=np.array(rob.cfg.keypoint_names))
    plain = summarize(scored, rob)
    assert plain["keypoint_error_mm"]["median"] == pytest.approx(200.0, abs=0.01)
    assert plain["verdict"].startswith("FAIL") and "keypoint_error_median_frac_height" in plain["verdict"]
    replanned = summarize(scored, rob, replanned_path=True)
    assert replanned["pose_error_mm"]["max"] < 1e-6
    assert replanned["path_deviation_mm"]["median"] == pytest.approx(200.0, abs=0.01)
    assert replanned["verdict"].startswith("PASS") and "pose_error_median_frac_height" in replanned["verdict"]
    bent = behind.copy()
    bent[:, 1:] += np.array([0.0, 0.0, 0.1])               # and a pose 10 cm off: the pose verdict fails
    scored.reference[:] = bent
    assert summarize(scored, rob, replanned_path=True)["verdict"].startswith("FAIL")
