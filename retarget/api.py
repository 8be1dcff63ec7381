"""``retarget_motion``: HumanMotion (SMPL-22, y up) -> JointTrajectory for a robot, plus quality numbers.

Stage API called by ``parco run`` and ``parco retarget``.  Steps: validate the input, scale it to
robot keypoint targets (``retarget.scaling``), solve the per-frame IK (``retarget.solver``) with
stance feet anchored where they landed, optionally re-solve in windows for smoothness or balance
(``retarget.window``), then score the result (``retarget.quality.summarize``).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from parco.motion import HumanMotion
from parco.skeleton import SMPL22
from retarget.errors import RetargetError
from retarget.robot_model import LoadedRobot, load_robot
from retarget.scaling import Targets, scale_motion
from retarget.trajectory import STATUS_ACCEPTABLE, STATUS_FAILED, STATUS_INPUT_NAN, JointTrajectory


EXTRAPOLATE = True      # initial guess = constant-velocity prediction from the last two frames
GAITS = ("dynamic", "static")   # balance-mode plans of a clip with steps (``retarget_motion(gait=)``)
TOUCHDOWN_REACH_M = 0.015   # balance mode: a landing sole this close to its planned foothold is put on it


class MotionInputError(RetargetError):
    """The motion cannot be retargeted (wrong skeleton or shape, too short, NaN frames)."""

    def __init__(self, message: str, frames: list[int] | None = None):
        self.frames = list(frames or [])
        super().__init__(message)


def _joints_of(motion: HumanMotion | np.ndarray, fps: float | None) -> tuple[np.ndarray, float, str]:
    if isinstance(motion, HumanMotion):
        if motion.skeleton != SMPL22.name:
            raise MotionInputError(f"motion uses skeleton {motion.skeleton!r}; the retargeter maps SMPL-22 "
                                   f"(HumanML3D) joints only")
        return motion.joints, motion.fps, motion.text
    j = np.asarray(motion, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (SMPL22.n_joints, 3) or j.shape[0] < 1:
        raise MotionInputError(f"motion joints have shape {j.shape}, expected (T >= 1, 22, 3) SMPL-22 positions [m], y up")
    return j, float(fps or SMPL22.fps), ""


def _fill_nan(j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames with any NaN/inf -> (joints with those frames linearly interpolated, bad mask)."""
    bad = ~np.isfinite(j).all(axis=(1, 2))
    if not bad.any():
        return j, bad
    good = np.flatnonzero(~bad)
    if good.size == 0:
        raise MotionInputError("every frame of the motion contains NaN/inf; nothing to retarget",
                               frames=list(range(len(j))))
    out = j.copy()
    t = np.arange(len(j))
    flat = j[good].reshape(good.size, -1)
    out[bad] = np.stack([np.interp(t[bad], good, flat[:, c]) for c in range(flat.shape[1])], 1).reshape(-1, 22, 3)
    return out, bad


def solve_frames(robot: LoadedRobot, tg: Targets, fps: float, *, keep_going: bool,
                 skip: np.ndarray | None = None, com_targets: np.ndarray | None = None,
                 clearance: np.ndarray | None = None, dq_max: np.ndarray | None = None,
                 foot_anchors: np.ndarray | None = None) -> dict[str, Any]:
    """Per-frame IK over a whole clip; returns arrays (q, base_pos, base_quat, status, residual, iters).

    ``com_targets`` (T, 3) = (x, y, weight) per frame pulls the COM (the balance pass);
    ``clearance`` (T, 2) [m] minimum swing-foot height per frame, ``dq_max`` (n,) or (T, n) per-joint step
    bound [rad/frame] (default ``max_speed_rad_s / fps``), ``foot_anchors`` (T, 2, 2) sole xy to
    hold per frame (NaN: the default, a stance sole stays where it landed) -- all from the balance pass.
    """
    from retarget.solver import IKFailed, frame_solver, mat_to_quat

    fs = frame_solver(robot)
    cfg = robot.cfg
    T = tg.pos.shape[0]
    n = robot.n
    dq = cfg.max_speed_rad_s / fps if dq_max is None else dq_max
    q = np.zeros((T, n))
    base_pos = np.zeros((T, 3))
    base_quat = np.zeros((T, 4))
    status = np.zeros(T, np.int8)
    residual = np.zeros(T)
    iters = np.zeros(T, int)
    root_k = tg.names.index(cfg.root_keypoint)
    base_off = robot.rest.pos[root_k] - np.asarray(robot.model.qpos0[:3])
    quat_ref = mat_to_quat(tg.torso_rot[0])
    x_prev = np.r_[tg.pos[0, root_k] - base_off, np.zeros(3), np.clip(np.zeros(n), robot.lower, robot.upper)]
    q_prev = None
    warm = None
    prev_soles = None
    head = tg.torso_rot
    x_guess = None
    for t in range(T):
        anchors = None
        if prev_soles is not None and t > 0:
            anchors = np.where((tg.contact[t] & tg.contact[t - 1])[:, None], prev_soles[:, :2], np.nan)
        if foot_anchors is not None and t > 0:
            # planned footholds: a landing foot is put on its foothold when it is within reach
            # (``TOUCHDOWN_REACH_M``; otherwise it lands where it is: no one-frame jump); a stance
            # foot stays where it landed
            fa = foot_anchors[t].copy()
            if prev_soles is not None:
                held = tg.contact[t - 1][:, None] | (np.linalg.norm(prev_soles[:, :2] - fa, axis=1) > TOUCHDOWN_REACH_M)[:, None]
                fa = np.where(held, np.nan, fa)
            anchors = np.where(np.isfinite(fa), fa, np.nan if anchors is None else anchors)
        if skip is not None and skip[t]:
            r = None
        else:
            r = fs.solve(t, tg.pos[t], quat_ref, x_prev, tg.torso_rot[t], tg.foot_rot[t], head[t],
                         tg.contact[t], anchors, q_prev, dq[t] if np.ndim(dq) == 2 else dq, warm,
                         None if com_targets is None else com_targets[t], x_guess,
                         None if clearance is None else clearance[t])
        if r is None or r.status == STATUS_FAILED:
            if r is not None and not keep_going:
                raise IKFailed(t, r.ipopt_status, {"iterations": r.iters, "contact": tg.contact[t].tolist()})
            status[t] = STATUS_INPUT_NAN if r is None else STATUS_FAILED
            if t == 0:
                q[t], base_pos[t], base_quat[t] = x_prev[6:], x_prev[:3], quat_ref
            else:
                q[t], base_pos[t], base_quat[t] = q[t - 1], base_pos[t - 1], base_quat[t - 1]
            residual[t] = np.nan
            continue
        if r.residual > cfg.max_residual_m:
            if not keep_going:
                raise IKFailed(t, "unreachable", {"residual_m": round(r.residual, 4),
                                                  "max_residual_m": cfg.max_residual_m})
            r.status = max(r.status, STATUS_ACCEPTABLE)
        q[t], base_pos[t], base_quat[t] = r.x[6:], r.x[:3], r.base_quat
        status[t], residual[t], iters[t] = r.status, r.residual, r.iters
        quat_ref = r.base_quat
        x_new = np.r_[r.x[:3], np.zeros(3), r.x[6:]]
        # constant-velocity prediction as the initial guess (base rotation rate kept in the new chart)
        x_guess = np.r_[2 * x_new[:3] - x_prev[:3], r.x[3:6], 2 * x_new[6:] - x_prev[6:]] if EXTRAPOLATE else None
        x_prev = x_new
        q_prev = r.x[6:]
        warm = r
        prev_soles = r.soles
    return {"q": q, "base_pos": base_pos, "base_quat": base_quat, "status": status, "residual": residual,
            "iters": iters}


def _resample_result(res: dict[str, Any], times: np.ndarray) -> dict[str, Any]:
    """A ``solve_frames`` result at fractional frames ``times`` (linear; quaternions normalised,
    status the worse neighbour) -- the starting point of the balance pass on a slowed clip."""
    from retarget.retime import resample

    i0 = np.minimum(np.floor(times).astype(int), len(res["q"]) - 1)
    i1 = np.minimum(i0 + 1, len(res["q"]) - 1)
    quat = resample(res["base_quat"], times)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return {"q": resample(res["q"], times), "base_pos": resample(res["base_pos"], times), "base_quat": quat,
            "status": np.maximum(res["status"][i0], res["status"][i1]), "residual": resample(res["residual"], times),
            "iters": res["iters"][i0]}


def retarget_motion(motion: HumanMotion | np.ndarray, robot=None, *, balance: bool = False,
                    keep_going: bool = False, smooth: bool = False, fps: float | None = None,
                    quality: bool = True, retime: float | None = None,
                    gait: str = "dynamic") -> tuple[JointTrajectory, dict]:
    """Retarget a motion onto a robot.

    Args:
        motion: ``HumanMotion`` (SMPL-22) or a (T, 22, 3) array of joint positions [m], y up.
        robot: ``RobotSpec`` (default: ``retarget.robots.default_robot()``).
        balance: balance-aware mode: a preview QP moves the COM path so that COM and cart-table
            ZMP stay inside the support polygon, then the IK is re-solved tracking it.
        keep_going: flag failed/unreachable/NaN frames in ``status`` instead of raising.
        smooth: re-solve in windows with an acceleration penalty (implied by ``balance``).
        fps: frame rate for an array input (default 20).
        quality: compute the quality summary (``retarget.quality.summarize``).
        gait: with ``balance``, the plan of a clip with single support: "dynamic" (default: a ZMP
            preview over planned footholds at about the human's pace, ``retime.time_warp(dynamic=True)``)
            or "static" (the COM carried over each stance foot, slowed up to x3.5); reported as
            ``summary["gait_plan"]`` (None for a clip without steps).  ``parco run`` re-plans
            with "static" when the dynamic plan fails the MuJoCo check.
        retime: slow the motion by this factor (>= 1) before retargeting, at the same fps.
            Default: 1 without ``balance``; with it ``retarget.retime.time_warp`` (stepping
            clips are slowed until each double support lasts long enough to shift the weight).
            The factor is reported as ``summary["retime_factor"]``; the trajectory is longer.

    Returns:
        (trajectory, summary) -- the summary is JSON-able (timings, failures, quality numbers).

    Raises:
        MotionInputError: bad shapes, non-SMPL-22 skeleton, NaN frames without ``keep_going``.
        retarget.solver.IKFailed: a frame failed or was unreachable (without ``keep_going``).
        ConfigError / RobotModelError: the robot files are inconsistent.
    """
    from retarget.robots import default_robot

    t0 = time.perf_counter()
    if gait not in GAITS:
        raise RetargetError(f"gait {gait!r} is unknown; expected one of {', '.join(GAITS)}")
    spec = robot if robot is not None else default_robot()
    joints, fps_, text = _joints_of(motion, fps)
    joints, bad = _fill_nan(joints)
    if bad.any() and not keep_going:
        raise MotionInputError(f"motion has NaN/inf at frames {np.flatnonzero(bad)[:10].tolist()}; "
                               f"fix them or pass --keep-going to hold the previous pose there",
                               frames=np.flatnonzero(bad).tolist())
    from retarget.scaling import human_leg_length, to_mujoco

    leg = human_leg_length(to_mujoco(joints))
    if not leg > 0.05:
        raise MotionInputError(f"motion has a degenerate skeleton (median hip-knee-ankle length {leg:.3f} m); "
                               f"expected SMPL-22 joint positions in metres")
    rob = load_robot(spec)
    t_load = time.perf_counter()
    from retarget.retime import ground_flight, resample, time_warp

    def flight_support(joints):
        """Targets and the frames stood on: grounded flights (both feet), long flights on a low foot,
        hops and taps (one foot: ``hop_support``, ``tap_support``)."""
        tg = scale_motion(joints, fps_, rob.cfg, rob.rest)
        ground = ground_flight(tg.contact, fps_) if balance else np.zeros(len(joints), bool)
        low, hop = np.zeros((len(joints), 2), bool), np.zeros((len(joints), 2), bool)
        if balance:
            from parco.cleanup import foot_measures
            from retarget.retime import hop_support, low_foot_support, tap_support

            height = foot_measures(joints, fps_)[0]
            low = low_foot_support(tg.contact, height, rob.cfg.foot.contact_height_m, fps_)
            hop = hop_support(tg.contact, height, fps_)
            if {"L_ankle", "R_ankle"} <= set(tg.names):
                ankles = [tg.names.index(n) for n in ("L_ankle", "R_ankle")]
                hop = hop | tap_support(tg.contact | ground[:, None] | low | hop, tg.pos[:, ankles, :2], fps_)
        return tg, ground, low, hop

    def supported(tg, regrounded=False):
        """The grounded flights on both feet, the low-foot and hop flights on that foot; with
        ``regrounded`` also the short flights the contact of a resampled clip has where one foot
        lifts as the other lands (``ground_flight`` again)."""
        extra = ground[:, None] | low | hop
        if regrounded:
            extra = extra | ground_flight(tg.contact | extra, fps_)[:, None]
        return dataclasses.replace(tg, contact=tg.contact | extra) if extra.any() else tg

    tg, ground, low, hop = flight_support(joints)
    tg = supported(tg)
    settle = 0
    if balance and gait == "dynamic":       # a clip cut mid-step: put the foot down and stand (gait.settle_end)
        from retarget.gait import settle_end

        joints, settle = settle_end(joints, tg.contact, fps_)
        if settle:
            bad = np.r_[bad, np.zeros(settle, bool)]
            tg, ground, low, hop = flight_support(joints)
            tg = supported(tg)
    if retime is None:
        times = (time_warp(tg.contact, fps_, dynamic=gait == "dynamic") if balance
                 else np.arange(len(joints), dtype=float))
    elif np.isfinite(retime) and retime >= 1.0:
        times = np.linspace(0.0, len(joints) - 1, int(round((len(joints) - 1) * retime)) + 1)
    else:
        raise MotionInputError(f"retime factor {retime!r} is invalid; expected a number >= 1 (1 = human pace)")
    factor = (len(times) - 1) / max(len(joints) - 1, 1)
    slowed = len(times) != len(joints)
    if slowed and balance:      # per-frame pass at human pace, resampled: the balance pass re-solves anyway
        # (every frame, with ``keep_going``: its failures raise there), so this warm start flags its
        # failed or unreachable frames instead of stopping the run (a generated walk's frame 10.01 cm
        # off at human pace was 5.8 cm off after the balance pass)
        res = _resample_result(solve_frames(rob, tg, fps_, keep_going=True, skip=bad), times)
    if slowed:
        joints = resample(joints, times)
        bad = resample(bad.astype(float), times) > 0
        ground = resample(ground.astype(float), times) > 0
        low = resample(low.astype(float), times) > 0
        hop = resample(hop.astype(float), times) > 0
        tg = supported(scale_motion(joints, fps_, rob.cfg, rob.rest), regrounded=balance)
    if not (slowed and balance):
        res = solve_frames(rob, tg, fps_, keep_going=keep_going, skip=bad)
    t_ik = time.perf_counter()
    mode = "per_frame"
    if balance:
        from retarget.window import balance_pass

        if gait == "dynamic":
            from retarget.gait import open_double_support

            tg = dataclasses.replace(tg, contact=open_double_support(tg.contact, fps_))

        res = balance_pass(rob, tg, fps_, res, keep_going=keep_going, skip=bad, gait_plan=gait)
        mode = "balance"
    if smooth:
        from retarget.window import commanded_targets, solve_windows

        ff = res.pop("feed_forward", None)
        if "q_planned" in res:          # the windows smooth the plan, then the feed-forward goes back on
            res = dict(res, q=res.pop("q_planned"))
        res = solve_windows(rob, tg, fps_, res, keep_going=keep_going)
        if ff is not None:
            res["q_planned"] = res["q"].copy()
            res["q"] = commanded_targets(rob, res["q_planned"], ff, fps_)
        mode = "balance+smooth" if balance else "smooth"
    t_done = time.perf_counter()
    traj = JointTrajectory(robot=rob.name, model_hash=rob.model_hash, joint_names=rob.joint_names, q=res["q"],
                           base_pos=res["base_pos"], base_quat=res["base_quat"], fps=fps_, status=res["status"],
                           residual=np.nan_to_num(res["residual"], nan=-1.0), reference=tg.pos,
                           reference_names=tg.names, text=text,
                           q_planned=res.get("q_planned"))     # set where the servo feed-forward was added
    summary: dict[str, Any] = {
        "robot": rob.name, "frames": int(len(joints)), "fps": fps_, "mode": mode,
        "retime_factor": round(float(factor), 3), "flight_frames_grounded": int(ground.sum()),
        "flight_frames_on_low_foot": int(low.any(axis=1).sum()), "frames_stood_hop_or_tap": int(hop.any(axis=1).sum()),
        "settle_frames_added": settle,      # input frames appended by gait.settle_end (before the retime)
        "scale": round(tg.scale, 5), "human_height_m": round(tg.human_height_m, 3),
        "robot_height_m": round(rob.rest.height, 3),
        "seconds": {"load": round(t_load - t0, 4), "per_frame_ik": round(t_ik - t_load, 4),
                    "window": round(t_done - t_ik, 4), "total": round(t_done - t0, 4)},
        "frames_per_s": round(len(joints) / max(t_ik - t_load, 1e-9), 1),
        "mean_iterations": float(np.mean(res["iters"])) if "iters" in res else None,
        "status_counts": {k: int(np.sum(res["status"] == v)) for k, v in
                          (("ok", 0), ("acceptable", 1), ("failed", 2), ("input_nan", 3))},
        "contact_frames": {"left": int(tg.contact[:, 0].sum()), "right": int(tg.contact[:, 1].sum())},
    }
    summary.update(res.get("window_summary", {}))
    summary.update(res.get("balance_summary", {}))
    if quality:
        from retarget.quality import summarize

        scored = traj
        if "q_planned" in res:      # sag-compensated targets: score the pose the robot is expected to reach
            scored = JointTrajectory(robot=rob.name, model_hash=rob.model_hash, joint_names=rob.joint_names,
                                     q=res["q_planned"], base_pos=res["base_pos"], base_quat=res["base_quat"],
                                     fps=fps_, status=res["status"], residual=traj.residual, reference=tg.pos,
                                     reference_names=tg.names, text=text)
        summary["quality"] = summarize(scored, rob, contact=tg.contact, replanned_path=balance)
    return traj, summary
