"""Balance mode for open-loop servos: retiming, weight-shift phases, swing clearance, flat feet,
leg speed bounds -- pure functions against hand-built contact patterns, one synthetic walk end to
end, and (slow) corpus stepping clips through the MuJoCo check."""
from __future__ import annotations

import numpy as np
import pytest

from retarget.api import retarget_motion
from retarget.robot_model import load_robot
from retarget.robots import default_robot
from retarget.synthetic import synthetic_clip
from retarget.gait import (SWING_TARGET_M, balance_speed_bounds, bend_knees, crouch, flat_feet, plan_footsteps, support_phases,
                           swing_clearance, swing_lift)
from retarget.retime import DS_MIN_S, MAX_RETIME, STEP_RETIME, ground_flight, resample, time_warp

FPS = 20.0


def _contact(pattern: str) -> np.ndarray:
    """'3' both feet, '1' left only, '2' right only, '0' flight."""
    return np.array([[c in "13", c in "23"] for c in pattern], bool)


def test_time_warp_keeps_standing_clips_and_stretches_double_support():
    assert np.array_equal(time_warp(_contact("3" * 30), FPS), np.arange(30.0))
    c = _contact("3" * 6 + "1" * 10 + "33" + "2" * 10 + "3" * 6)
    tt = time_warp(c, FPS, step_factor=2.0, ds_min_s=1.0, max_factor=4.0)
    assert tt[0] == 0 and np.isclose(tt[-1], len(c) - 1) and np.all(np.diff(tt) > 0)
    factor = (len(tt) - 1) / (len(c) - 1)
    assert 2.0 <= factor <= 4.0 + 1e-9
    # the 2-frame double support between the steps now lasts about ds_min_s (its intervals stretched)
    assert np.sum((tt >= 15) & (tt <= 18)) / FPS >= 0.9
    # single support is slowed by step_factor only
    assert np.sum((tt >= 7) & (tt <= 14)) / FPS == pytest.approx(7 * 2.0 / FPS, abs=2 / FPS)
    # the overall cap keeps the shape
    capped = time_warp(c, FPS, step_factor=2.0, ds_min_s=1.0, max_factor=2.5)
    assert (len(capped) - 1) / (len(c) - 1) == pytest.approx(2.5, abs=0.05)
    assert DS_MIN_S > 0 and STEP_RETIME >= 1 and MAX_RETIME >= STEP_RETIME


def test_short_flight_gaps_are_grounded_long_jumps_are_not():
    c = _contact("3" * 4 + "1" * 5 + "00" + "2" * 5 + "0" * 8 + "3" * 4)
    g = ground_flight(c, FPS, max_s=0.15)
    assert g.tolist() == [False] * 9 + [True] * 2 + [False] * 17


def test_resample_is_exact_on_linear_motion():
    T = 11
    x = np.linspace(0, 1, T)[:, None, None] * np.array([1.0, 2.0, 3.0])
    y = resample(x, 2.0)
    assert y.shape == (21, 1, 3)
    assert np.allclose(y[:, 0, 0], np.linspace(0, 1, 21))
    assert np.allclose(resample(x, np.array([0.0, 5.5, 10.0]))[:, 0, 2], [0.0, 1.65, 3.0])


def test_support_phases_plan_the_weight_shift_before_lift_off_and_after_landing():
    c = _contact("3" * 10 + "1" * 10 + "3" * 10)
    plan = support_phases(c, FPS, shift_s=0.2)           # 4 frames
    assert plan[6:10].tolist() == [[True, False]] * 4 and plan[5].all()
    assert plan[20:24].tolist() == [[True, False]] * 4 and plan[24].all()
    assert np.array_equal(plan[10:20], c[10:20])


def test_swing_clearance_profile():
    c = _contact("3" * 5 + "1" * 9 + "3" * 5)
    h = swing_clearance(c, 0.02)
    assert np.all(h[c] == 0) and np.all(h[:, 0] == 0)
    sw = h[5:14, 1]
    assert np.all(sw > 0) and sw.max() == pytest.approx(0.02) and np.argmax(sw) == 4
    assert np.allclose(sw, sw[::-1])                    # symmetric: lift and land alike


def test_leg_speed_bound_and_flat_feet():
    rob = load_robot(default_robot())
    dq = balance_speed_bounds(rob, FPS)
    leg = rob.cfg.balance.leg_max_speed_rad_s
    for name, d in zip(rob.joint_names, dq):
        want = leg if any(k in name for k in ("hip", "knee", "ank")) else rob.cfg.max_speed_rad_s
        assert d == pytest.approx(want / FPS)
    from retarget.scaling import scale_motion

    tg = scale_motion(synthetic_clip("walk", 1.0, seed=1), FPS, rob.cfg, rob.rest)
    flat = flat_feet(rob, tg)
    ka, kt = tg.names.index("L_ankle"), tg.names.index("L_foot")
    rest = rob.rest.pos[kt] - rob.rest.pos[ka]
    d = flat.pos[:, kt] - flat.pos[:, ka]
    assert np.allclose(d[:, 2], rest[2]) and np.allclose(np.linalg.norm(d, axis=1), np.linalg.norm(rest))
    others = [i for i, n in enumerate(tg.names) if n not in ("L_foot", "R_foot")]
    assert np.array_equal(flat.pos[:, others], tg.pos[:, others])


def test_swing_lift_lands_without_vertical_speed():
    s = np.linspace(0, 1, 201)
    z = swing_lift(s)
    assert z[0] == pytest.approx(0) and z[-1] == pytest.approx(0, abs=1e-12) and z[100] == pytest.approx(1)
    slope = np.gradient(z, s)
    assert abs(slope[0]) < 0.05 and abs(slope[-1]) < 0.05       # sin(pi s) would land at slope -pi


def test_swing_leg_keeps_the_full_servo_bound():
    rob = load_robot(default_robot())
    c = _contact("3" * 4 + "1" * 6 + "3" * 4)                     # right foot swings in frames 4..9
    dq = balance_speed_bounds(rob, FPS, c)
    assert dq.shape == (14, rob.n)
    full, leg = rob.cfg.max_speed_rad_s / FPS, rob.cfg.balance.leg_max_speed_rad_s / FPS
    r_knee, l_knee = rob.joint_names.index("r_knee"), rob.joint_names.index("l_knee")
    assert dq[4, r_knee] == pytest.approx(leg)                   # lift-off frame: the load left at t-1
    assert np.allclose(dq[5:10, r_knee], full) and np.allclose(dq[:, l_knee], leg)
    assert np.allclose(dq[10:, r_knee], leg)


def _stepping_targets(rob):
    from retarget.scaling import scale_motion

    tg = scale_motion(synthetic_clip("walk", 1.0, seed=1), FPS, rob.cfg, rob.rest)
    T = tg.pos.shape[0]
    c = np.ones((T, 2), bool)
    c[5:15, 1] = False                                            # right foot: stance, swing, stance
    import dataclasses

    return dataclasses.replace(tg, contact=c)


def test_footstep_plan_holds_footholds_and_plans_a_flat_landing_swing():
    rob = load_robot(default_robot())
    tg = _stepping_targets(rob)
    T = tg.pos.shape[0]
    rng = np.random.default_rng(0)
    soles = np.zeros((T, 2, 3))
    soles[:, 0, :2] = [0.0, 0.05]
    soles[:, 1, :2] = [0.0, -0.05]
    soles[15:, 1, 0] = 0.08                                       # the right foot lands 8 cm ahead
    soles[:, :, :2] += rng.normal(0, 0.002, (T, 2, 2))            # the per-frame solution wobbles
    feet = np.tile(np.eye(3).reshape(-1), (T, 2, 1))
    kp = tg.pos.copy()
    out, anchors, feet_p, soles_p, _ = plan_footsteps(rob, tg, kp, feet, soles, limit=False)
    assert np.all(np.isnan(anchors[5:15, 1])) and np.isfinite(anchors[:, 0]).all()
    assert np.allclose(anchors[15:, 1], np.median(soles[15:, 1, :2], axis=0))   # one foothold per stance
    assert np.allclose(soles_p[15:, 1, :2], anchors[15:, 1]) and np.allclose(soles_p[15:, 1, 2], 0)
    sw = soles_p[5:15, 1]
    assert np.all(np.diff(sw[:, 0]) > 0)                          # forward, monotone
    assert sw[:, 2].max() == pytest.approx(SWING_TARGET_M, rel=0.05) and sw[0, 2] < 0.1 * SWING_TARGET_M
    ka = tg.names.index("R_ankle")
    off = out.pos[15:, ka] - soles_p[15:, 1]
    assert np.allclose(off, off[0])                               # ankle target rigid over the foothold
    others = [i for i, n in enumerate(tg.names) if not n.startswith(("L_ankle", "L_foot", "R_ankle", "R_foot"))]
    assert np.array_equal(out.pos[:, others], tg.pos[:, others])


def test_crouch_removes_the_pelvis_bob_and_caps_the_height():
    import dataclasses

    rob = load_robot(default_robot())
    tg = _stepping_targets(rob)
    root = tg.names.index(rob.cfg.root_keypoint)
    tg.pos[:, root, 2] += 0.01 * np.sin(np.linspace(0, 8 * np.pi, len(tg.pos)))   # a 4-step bob
    out, dz = crouch(rob, tg, 0.02)
    assert np.ptp(out.pos[:, root, 2]) < 0.25 * np.ptp(tg.pos[:, root, 2])   # bob removed, height kept low
    ka, kk = tg.names.index("L_ankle"), tg.names.index("L_knee")
    assert np.array_equal(out.pos[:, ka], tg.pos[:, ka])
    assert np.allclose(out.pos[:, kk, 2] - tg.pos[:, kk, 2], 0.5 * dz)
    high = tg.pos.copy()
    high[:, root, 2] += 1.0                                       # a pelvis far above the robot's reach
    _, dz_high = crouch(rob, dataclasses.replace(tg, pos=high), 0.02)
    assert np.ptp(dz_high + high[:, root, 2]) < 1e-12             # held at straight-leg height - 2 cm


def test_bent_knee_targets_keep_the_robot_segment_lengths_and_point_forward():
    rob = load_robot(default_robot())
    tg = _stepping_targets(rob)
    out, _ = crouch(rob, tg, 0.02)
    out = bend_knees(rob, out)
    for side in ("L", "R"):
        kh, kk, ka = (tg.names.index(f"{side}_{j}") for j in ("hip", "knee", "ankle"))
        l1 = np.linalg.norm(rob.rest.pos[kk] - rob.rest.pos[kh])
        l2 = np.linalg.norm(rob.rest.pos[ka] - rob.rest.pos[kk])
        H, K, A = out.pos[:, kh], out.pos[:, kk], out.pos[:, ka]
        reach = np.linalg.norm(A - H, axis=1) < l1 + l2 - 1e-6
        assert reach.any()
        assert np.allclose(np.linalg.norm(K - H, axis=1)[reach], l1, atol=1e-9)
        assert np.allclose(np.linalg.norm(A - K, axis=1)[reach], l2, atol=1e-9)
        mid = 0.5 * (H + A)
        fwd = np.einsum("ti,ti->t", K - mid, tg.foot_rot[:, "LR".index(side), :, 0])
        assert np.all(fwd[reach] > 0)                                 # knees bend forward


def test_static_gait_slows_a_walk_and_centres_the_com_over_the_stance_foot():
    walk = synthetic_clip("walk", 2.0, seed=3)
    traj, s = retarget_motion(walk, balance=True, quality=False, gait="static")
    assert s["gait_plan"] == "static"
    assert s["retime_factor"] >= STEP_RETIME and traj.fps == FPS
    assert traj.n_frames == s["frames"] == round((len(walk) - 1) * s["retime_factor"]) + 1
    assert traj.reference.shape[0] == traj.n_frames          # the reference is the slowed human motion
    sup = s["support"]     # the clip starts in single support, so the first frames stay short of the margin
    assert sup["com_margin_min_mm_after"] > sup["com_margin_min_mm_before"] + 10
    assert sup["zmp_margin_min_mm_after"] > sup["zmp_margin_min_mm_before"] + 40
    dev = s["deviation"]
    assert dev["crouch_mm_mean"] > 0 and len(dev["foothold_moves_mm"]) >= 1   # crouched, footholds planned
    _, plain = retarget_motion(walk, balance=True, retime=1.0, quality=False, gait="static")
    assert plain["retime_factor"] == 1.0 and plain["frames"] == len(walk)
    with pytest.raises(Exception, match="retime"):
        retarget_motion(walk, balance=True, retime=0.5, quality=False)


@pytest.mark.slow
@pytest.mark.parametrize("gait", ["dynamic", "static"])  # the default and its fallback
@pytest.mark.parametrize("base", [19, 5, 2])      # stepping, walking, turning
def test_corpus_stepping_clip_passes_the_dynamic_check(base, gait):
    from parco.corpus.build import CorpusConfig, make_base
    from sim.api import check_trajectory

    clip = make_base(CorpusConfig(), base, with_mirror=False)[0]
    spec = default_robot()
    traj, s = retarget_motion(np.asarray(clip.rendered.joints, float), spec, balance=True, keep_going=True,
                              fps=FPS, quality=False, gait=gait)
    assert s["gait_plan"] == gait
    assert s["retime_factor"] <= 1.5 if gait == "dynamic" else s["retime_factor"] >= 2.0   # human pace / slowed
    rep = check_trajectory(traj, spec)
    assert rep.passed, (rep.reason, s["retime_factor"])
