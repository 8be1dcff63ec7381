"""Balance check on the inline biped: standing, leaning past the toes, falling, ZMP vs CoP, bad input."""
import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
from sim_models import BIPED, JOINTS, TOE_X, lean_trajectory, smooth_ramp, write_model

from parco.errors import BridgeError, ContractError
from retarget.trajectory import JointTrajectory
from sim.api import check_trajectory, run_check
from sim.model import ModelMismatchError, bind_trajectory, load_robot
from sim.report import BalanceReport
from sim.settings import CheckSettings, SettingsError

FPS = 50.0
FALLS = {"fall_tilt", "fall_com_height", "fall_contact"}


@pytest.fixture(scope="module")
def xml(tmp_path_factory):
    return write_model(tmp_path_factory.mktemp("biped"))


@pytest.fixture(scope="module")
def lean(xml):
    """Stand 1 s, lean 0.4 rad forward over 1.5 s (COM ends past the toes), hold 0.5 s."""
    t = np.arange(int(3 * FPS)) / FPS
    return lean_trajectory(xml, smooth_ramp(t, 1.0, 2.5, 0.4), FPS)


def test_standing_pose_passes(xml):
    traj = lean_trajectory(xml, np.zeros(100), 20.0)
    result = run_check(traj, SimpleNamespace(xml_path=xml))
    report = result.report
    weight = load_robot(xml).total_mass * 9.81                         # the feet carry exactly m·g
    assert np.abs(result.playback.normal_force[50:] / weight - 1).max() < 0.005
    assert report.passed and report.reason == "ok" and report.failure_kind is None
    s = report.summary
    assert s["kin_min_zmp_margin_m"] > 0.04 and s["dyn_min_cop_margin_m"] > 0.04   # COM over both feet
    assert s["dyn_max_tilt_deg"] < 1 and s["joint_error_max_rad"] < 0.01
    assert s["actuators_force_limited"] and s["actuator_saturation_max_frac"] == 0
    assert report.trajectory_hash == traj.content_hash() and not any(report.warnings.values())


def test_com_outside_support_fails_at_the_right_time_with_the_right_reason(xml, lean):
    result = run_check(lean, xml)
    report = result.report
    # reference: first frame whose static COM projection is in front of the toes
    t_cross = result.kinematic.time_s[np.argmax(result.kinematic.com[:, 0] > TOE_X)]
    kin = next(f for f in report.failures if f.kind == "zmp_outside_support")
    assert abs(kin.time_s - t_cross) < 0.1 and "outside the support polygon" in kin.message
    assert not report.passed and report.failure_time_s <= kin.time_s
    assert report.failure_kind in ("zmp_outside_support", "cop_on_edge")
    assert report.failure_time_s > 1.0                                  # the standing second was fine


def test_tipping_over_is_caught_as_a_fall(xml, lean):
    report = check_trajectory(lean, xml, settings=CheckSettings(kinematic_fails=False))
    kinds = {f.kind for f in report.failures}
    assert not report.passed and kinds & FALLS, report.failures
    t_fall = min(f.time_s for f in report.failures if f.kind in FALLS)
    assert 1.8 < t_fall < 3.5
    cop = next(f for f in report.failures if f.kind == "cop_on_edge")
    assert cop.time_s < t_fall                                          # the CoP edge warns before the fall


def test_formula_zmp_matches_contact_cop_on_a_slow_clip(xml):
    t = np.arange(int(4 * FPS)) / FPS
    ramp = np.minimum(1.0, t)
    traj = lean_trajectory(xml, 0.05 * np.sin(2 * np.pi * 0.4 * t) * ramp, FPS,
                           arm_rad=0.6 * np.sin(2 * np.pi * 0.5 * t) * ramp)
    result = run_check(traj, xml)
    assert result.report.passed, result.report.reason
    assert result.report.summary["zmp_vs_cop_rms_m"] < 0.005            # ZMP of the simulated states
    pb, ks = result.playback, result.kinematic                          # ZMP of the reference itself
    ref = np.stack([np.interp(pb.time_s, ks.time_s, ks.zmp[:, j]) for j in (0, 1)], axis=1)
    ok = np.isfinite(pb.cop).all(axis=1)
    assert np.sqrt(np.mean(np.sum((ref - pb.cop)[ok] ** 2, axis=1))) < 0.005


def test_robustness_reruns_report_a_pass_rate(xml):
    traj = lean_trajectory(xml, np.zeros(40), 20.0)
    report = check_trajectory(traj, xml, settings=CheckSettings(robustness=True, robustness_min_pass_rate=1.0))
    rob = report.robustness
    assert report.passed and rob["pass_rate"] == 1.0 and len(rob["runs"]) == 5
    assert {r["name"] for r in rob["runs"]} >= {"friction -30%", "servo gain +20%", "delay +20 ms"}


def test_report_json_round_trip(xml, lean, tmp_path):
    report = check_trajectory(lean, xml)
    report.save(tmp_path / "r.json")
    raw = json.loads((tmp_path / "r.json").read_text())
    assert raw["schema"] == "BalanceReport/1" and raw["passed"] is False
    assert raw["settings"]["control_hz"] == 50.0 and len(raw["dynamic"]["time_s"]) == len(raw["dynamic"]["tilt_deg"])
    back = BalanceReport.load(tmp_path / "r.json")
    assert back.to_dict() == report.to_dict()
    with pytest.raises(ContractError, match="BalanceReport/1"):
        BalanceReport.from_dict({**raw, "schema": "BalanceReport/0"})


def test_trajectory_for_another_model_is_refused(xml, tmp_path):
    other = write_model(tmp_path, BIPED.replace('mass="1.5"', 'mass="1.6"'), "other.xml")
    traj = lean_trajectory(other, np.zeros(10), 20.0)
    with pytest.raises(ModelMismatchError, match="sha256") as exc:
        check_trajectory(traj, xml)
    assert exc.value.field == "model_hash" and isinstance(exc.value, BridgeError)
    # hash check off: the joint names still have to match
    renamed = dataclasses.replace(traj, joint_names=("elbow",) + JOINTS[1:])
    with pytest.raises(ModelMismatchError, match="elbow") as exc:
        check_trajectory(renamed, xml, settings=CheckSettings(check_model_hash=False))
    assert exc.value.field == "joint_names"
    missing = dataclasses.replace(traj, joint_names=JOINTS[1:], q=traj.q[:, 1:])
    with pytest.raises(ModelMismatchError, match="lacks actuated joints"):
        check_trajectory(missing, xml, settings=CheckSettings(check_model_hash=False))


def test_nan_and_zero_length_trajectories_give_clear_errors(xml):
    good = lean_trajectory(xml, np.zeros(5), 20.0)
    q = good.q.copy()
    q[3, 1] = np.nan
    with pytest.raises(ContractError, match=r"NaN.*\[3\]"):
        dataclasses.replace(good, q=q)
    with pytest.raises(ContractError, match="zero frames"):
        lean_trajectory(xml, np.zeros(0), 20.0)
    # the sim's own guard, for trajectory-like objects that skipped JointTrajectory's validation
    fake = SimpleNamespace(**{f.name: getattr(good, f.name) for f in dataclasses.fields(good)})
    fake.q = q
    with pytest.raises(BridgeError, match=r"q has NaN/inf at frames \[3\]"):
        bind_trajectory(fake, load_robot(xml))


def test_settings_are_validated_and_recorded():
    with pytest.raises(SettingsError, match="interpolation"):
        CheckSettings(interpolation="cubic")
    with pytest.raises(SettingsError, match="control_hz"):
        CheckSettings(control_hz=0)
    s = CheckSettings(actuation_delay_s=0.02)
    assert CheckSettings.from_dict(s.to_dict()) == s
    with pytest.raises(SettingsError, match="no_such"):
        CheckSettings.from_dict({"no_such": 1})


def test_linear_interpolation_and_delay_change_the_playback_not_the_verdict(xml):
    t = np.arange(int(2 * FPS)) / FPS
    traj = lean_trajectory(xml, np.zeros_like(t), FPS, arm_rad=smooth_ramp(t, 0.2, 1.2, 1.0))
    base = run_check(traj, xml)
    late = run_check(traj, xml, settings=CheckSettings(actuation_delay_s=0.04, interpolation="linear"))
    assert base.report.passed and late.report.passed
    lag = lambda r: r.report.tracking["joints"]["shoulder"]["max"]  # noqa: E731
    assert lag(late) > lag(base) + 0.01                                 # 40 ms late tracks worse


def test_targets_beyond_the_servo_range_are_reported_and_fail_tracking(xml):
    t = np.arange(40) / 20.0
    traj = lean_trajectory(xml, np.zeros_like(t), 20.0, arm_rad=np.where(t > 1.0, 2.8, 0.0))   # range is ±2
    report = check_trajectory(traj, xml)
    assert report.summary["targets_outside_ctrlrange_joints"] == ["shoulder"]
    assert report.summary["kin_fastest_joint"] == "shoulder"
    assert report.summary["kin_max_joint_speed_rad_s"] == pytest.approx(2.8 * 20.0 / 2)   # central difference
    assert report.summary["targets_outside_ctrlrange_frames"] == int((t > 1.0).sum())
    track = next(f for f in report.failures if f.kind == "tracking_joint")
    assert "shoulder" in track.message and 1.0 < track.time_s < 1.4


def test_sliding_stance_feet_are_measured_as_skating(xml):
    traj = lean_trajectory(xml, np.zeros(40), 20.0)
    pos = traj.base_pos.copy()
    pos[:, 0] += 0.05 * np.arange(40) / 20.0                           # whole robot slides at 5 cm/s
    report = check_trajectory(dataclasses.replace(traj, base_pos=pos), xml)
    assert report.summary["kin_max_stance_foot_speed_mps"] == pytest.approx(0.05, rel=1e-6)
    assert report.summary["kin_max_penetration_m"] == 0.0


def test_a_single_frame_is_checked_as_a_held_pose(xml):
    report = check_trajectory(lean_trajectory(xml, np.zeros(1), 20.0), xml)
    assert report.passed and report.n_frames == 1
    assert report.dynamic["time_s"][-1] >= CheckSettings().hold_end_s - 0.02      # held for hold_end_s
    leaning = check_trajectory(lean_trajectory(xml, np.full(1, 0.4), 20.0), xml)
    assert not leaning.passed and leaning.failure_time_s < 0.2                      # falls off the toes at once


def test_robustness_gate_fails_when_perturbed_reruns_fall(xml, lean):
    report = check_trajectory(lean, xml, settings=CheckSettings(robustness=True, robustness_min_pass_rate=0.5))
    rob = report.robustness
    assert rob["pass_rate"] == 0.0 and not any(r["passed"] for r in rob["runs"])
    gate = next(f for f in report.failures if f.kind == "robustness")
    assert "0% of perturbed reruns pass" in gate.message
    assert gate.time_s == pytest.approx(min(r["failure_time_s"] for r in rob["runs"]))


def test_kinematic_check_judges_the_planned_pose_and_the_playback_commands_q(xml):
    """``q`` = plan + a servo feed-forward: here both ankles 0.3 rad toe-down, so the commanded
    pose stands on the toe edges only (its ZMP is behind them); the plan stands on flat feet."""
    plan = lean_trajectory(xml, np.zeros(60), 20.0)
    ankles = [JOINTS.index("l_ankle"), JOINTS.index("r_ankle")]
    q_cmd = plan.q.copy()
    q_cmd[:, ankles] += 0.3
    commanded = dataclasses.replace(plan, q=q_cmd)                       # a /1-style trajectory
    both = dataclasses.replace(plan, q=q_cmd, q_planned=plan.q)
    as_commanded, as_planned, plan_only = (run_check(t, xml) for t in (commanded, both, plan))
    kin = next(f for f in as_commanded.report.failures if f.kind == "zmp_outside_support")
    assert "outside the support polygon" in kin.message
    assert as_commanded.report.summary["kinematic_pose"] == "commanded"
    assert as_commanded.report.summary["kin_min_zmp_margin_m"] < -0.02
    s = as_planned.report.summary
    assert s["kinematic_pose"] == "planned" and s["kin_zmp_violation"] is None
    assert "zmp_outside_support" not in {f.kind for f in as_planned.report.failures}
    assert s["kin_min_zmp_margin_m"] == plan_only.report.summary["kin_min_zmp_margin_m"] > 0.04
    np.testing.assert_array_equal(as_planned.kinematic.zmp, plan_only.kinematic.zmp)
    # the playback still commands q (the same targets and simulation as without a plan)
    np.testing.assert_array_equal(as_planned.binding.targets(), as_commanded.binding.targets())
    assert as_planned.binding.targets()[:, [as_planned.binding.robot.actuator_joints.index(j)
                                            for j in ("l_ankle", "r_ankle")]].min() == pytest.approx(0.3)
    assert as_planned.report.trajectory_hash == both.content_hash() != commanded.content_hash()
