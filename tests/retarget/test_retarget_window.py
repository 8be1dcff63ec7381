"""Post-passes: windowed smoothing lowers accelerations; balance moves the ZMP into the support polygon."""
from __future__ import annotations

import numpy as np
import pytest

from retarget.api import retarget_motion
from retarget.robot_model import load_robot
from retarget.robots import default_robot
from retarget.solver import com_qp
from retarget.synthetic import synthetic_clip
from retarget.window import support_halfplanes, support_margins


@pytest.fixture(scope="module")
def walk():
    return synthetic_clip("walk", 2.5, seed=3)


def test_smoothing_keeps_bounds_and_reduces_acceleration(walk):
    _, per_frame = retarget_motion(walk)
    traj, smooth = retarget_motion(walk, smooth=True)
    q0, q1 = per_frame["quality"], smooth["quality"]
    assert smooth["mode"] == "smooth" and smooth["window_failures"] == 0
    assert q1["speed_violations"] == 0 and q1["joint_limit_violations"] == 0
    assert q1["acceleration"]["max_rad_s2"] < q0["acceleration"]["max_rad_s2"]
    assert q1["skate_mm_per_frame"]["median"] < 5.0
    assert abs(q1["keypoint_error_mm"]["median"] - q0["keypoint_error_mm"]["median"]) < 3.0


def test_static_gait_moves_zmp_towards_support(walk):
    traj, s = retarget_motion(walk, balance=True, retime=1.0, gait="static")   # at human pace (no slow-down)
    sup = s["support"]
    assert s["mode"] == "balance"
    assert sup["zmp_margin_min_mm_before"] < -50                     # the human walk is not balanced as is
    assert sup["zmp_margin_min_mm_after"] > sup["zmp_margin_min_mm_before"] + 50
    q = s["quality"]
    assert q["joint_limit_violations"] == 0 and q["speed_violations"] == 0 and q["failed_frames"] == 0
    assert q["skate_mm_per_frame"]["median"] < 5.0 and q["penetration_max_mm"] <= 5.0
    dev = s["deviation"]
    assert dev["keypoint_error_median_mm_after"] >= dev["keypoint_error_median_mm_before"]
    # a human-pace walk takes longer steps than the robot can (gait.limit_steps): the body falls
    # behind the human path, reported as a deviation (and the keypoint error grows with it)
    assert dev["step_shift_max_mm"] > 50
    assert dev["keypoint_error_median_mm_after"] < dev["step_shift_max_mm"]


def test_balance_reaches_margin_on_a_feasible_lean():
    _, s = retarget_motion(synthetic_clip("reach", 3.0, seed=3), balance=True)
    assert s["support"]["zmp_margin_min_mm_after"] > s["support"]["margin_required_mm"] - 1.0
    assert s["support"]["com_margin_min_mm_after"] > s["support"]["margin_required_mm"] - 1.0


def test_com_qp_pulls_com_over_the_stance_foot():
    rob = load_robot(default_robot())
    T = 30
    eye = np.eye(3).reshape(-1)
    feet = np.stack([eye, eye])[None].repeat(T, 0)
    soles = np.array([[[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]]]).repeat(T, 0)
    contact = np.ones((T, 2), bool)
    contact[10:20, 1] = False                                        # left single stance in the middle
    A, b = support_halfplanes(rob, feet, soles, contact, 0.01)
    c_ref = np.zeros((T, 2))                                         # COM stays midway: unbalanced in 10..19
    c, slack = com_qp(c_ref, A, b, 0.2, 20.0)
    com = np.c_[c, np.full(T, 0.2)]
    cm, zm = support_margins(rob, feet, soles, com, contact, 20.0)
    assert slack.max() < 1e-6
    assert np.nanmin(cm) > 0.01 - 1e-4 and np.nanmin(zm) > 0.01 - 1e-4
    assert np.allclose(c[:3], 0.0, atol=5e-3) or np.nanmin(cm[:3]) > 0.01   # starts near the reference


def test_support_margin_geometry():
    rob = load_robot(default_robot())
    hl, hw = rob.foot_half
    eye = np.eye(3).reshape(-1)
    feet = np.stack([eye, eye])[None].repeat(3, 0)                   # (T, 2, 9) feet facing +x
    soles = np.array([[[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]]]).repeat(3, 0)
    com = np.array([[0.0, 0.0, 0.2]]).repeat(3, 0)
    cm, _ = support_margins(rob, feet, soles, com, np.ones((3, 2), bool), 20.0)
    assert np.allclose(cm, min(0.05 + hw, hl))                        # midway between the feet
    cm, _ = support_margins(rob, feet, soles, com, np.array([[True, False]] * 3), 20.0)
    assert np.allclose(cm, hw - 0.05)                                 # 5 cm beside the left foot: outside
    cm, _ = support_margins(rob, feet, soles, com, np.zeros((3, 2), bool), 20.0)
    assert np.isnan(cm).all()                                         # flight: no support
    A, b = support_halfplanes(rob, feet, soles, np.array([[True, False]] * 3), 0.0)
    inside = (A[0] @ np.array([0.0, 0.05]) <= b[0]).all()
    outside = (A[0] @ np.array([0.0, 0.0]) <= b[0]).all()
    assert inside and not outside
