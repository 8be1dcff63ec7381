"""Retarget quality checks: numbers (``summarize``), a JSON + PNG report (``write_report``), a verdict.

All distances are at robot scale in the MuJoCo world frame.  Foot contact on the robot side is
geometric: a foot is *in contact* in frame t when its lowest sole corner is within
``CONTACT_Z`` of the floor in both t and t+1; skating is the horizontal sole displacement over
such a pair [mm/frame].  Floating counts frames where the human foot was in contact but the
robot's lowest corner is higher than ``FLOAT_Z``.  Self-collision counts MuJoCo contacts between
robot geoms (penetration > 1 mm), excluding parent/child pairs and pairs already touching at q = 0.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np

from parco.contract import save_json
from retarget.robot_model import LoadedRobot
from retarget.trajectory import STATUS_FAILED, STATUS_INPUT_NAN, JointTrajectory

CONTACT_Z = 0.005          # [m]
FLOAT_Z = 0.005            # [m]
LIMIT_NEAR = 0.05          # fraction of a joint's range counted as "near a limit"
THRESHOLDS = {             # verdict: PASS when every one holds
    "joint_limit_violations": 0, "speed_violations": 0, "skate_median_mm_per_frame": 5.0,
    "penetration_max_mm": 5.0, "failed_frames": 0, "keypoint_error_median_frac_height": 0.1,
}
# When the root path was re-planned on purpose (balance mode: shorter steps, a COM plan), the world
# keypoint error mostly measures how far the robot falls behind the human's path; the verdict then
# judges the pose (keypoints relative to the root keypoint) with the same bound, and the path
# deviation is reported beside it as a deviation from the human reference.
REPLANNED_THRESHOLDS = {k: v for k, v in THRESHOLDS.items() if k != "keypoint_error_median_frac_height"} | {
    "pose_error_median_frac_height": THRESHOLDS["keypoint_error_median_frac_height"]}


def _fk_frames(rob: LoadedRobot, traj: JointTrajectory):
    import mujoco

    m = rob.model
    d = mujoco.MjData(m)
    T = traj.n_frames
    kp = np.zeros((T, len(rob.keypoints), 3))
    corners = np.zeros((T, 2, 4, 3))
    soles = np.zeros((T, 2, 3))
    for t in range(T):
        d.qpos[:3], d.qpos[3:7] = traj.base_pos[t], traj.base_quat[t]
        d.qpos[rob.joint_qpos] = traj.q[t]
        mujoco.mj_kinematics(m, d)
        R = d.xmat.reshape(-1, 3, 3)
        kp[t] = [d.xpos[b] + R[b] @ off for b, off in rob.keypoints]
        for s, b in enumerate(rob.foot_bodies):
            corners[t, s] = d.xpos[b] + rob.foot_corners[s] @ R[b].T
            soles[t, s] = d.xpos[b] + R[b] @ rob.sole_offset[s]
    return kp, corners, soles


def _self_collision_model(rob: LoadedRobot):
    """A copy of the model where robot geoms collide only with each other."""
    import mujoco

    m = copy.deepcopy(rob.model)
    robot_geom = m.geom_bodyid > 0
    m.geom_contype[:] = np.where(robot_geom, 4, 0)
    m.geom_conaffinity[:] = np.where(robot_geom, 4, 0)
    # NOTE: the broadphase filters on per-body masks computed at compile time; update them too
    m.body_contype[:] = np.where(np.arange(m.nbody) > 0, 4, 0)
    m.body_conaffinity[:] = np.where(np.arange(m.nbody) > 0, 4, 0)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rest_pairs = {tuple(sorted(m.geom_bodyid[[c.geom1, c.geom2]])) for c in d.contact[: d.ncon]}
    return m, d, rest_pairs


def self_collisions(rob: LoadedRobot, traj: JointTrajectory) -> tuple[int, int]:
    """(total contacts, frames with any) between robot geoms penetrating more than 1 mm."""
    import mujoco

    m, d, rest_pairs = _self_collision_model(rob)
    total = frames = 0
    for t in range(traj.n_frames):
        d.qpos[:3], d.qpos[3:7] = traj.base_pos[t], traj.base_quat[t]
        d.qpos[rob.joint_qpos] = traj.q[t]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        n = sum(1 for c in d.contact[: d.ncon] if c.dist < -1e-3
                and tuple(sorted(m.geom_bodyid[[c.geom1, c.geom2]])) not in rest_pairs)
        total += n
        frames += n > 0
    return total, frames


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else 0.0


def summarize(traj: JointTrajectory, rob: LoadedRobot, contact: np.ndarray | None = None, *,
              replanned_path: bool = False) -> dict[str, Any]:
    """Quality numbers of a trajectory (JSON-able); ``contact`` (T, 2) = human foot contacts.

    ``replanned_path``: the retargeter moved the root path on purpose (balance mode), so the
    verdict judges the pose error instead of the world keypoint error (``REPLANNED_THRESHOLDS``);
    both, and the root's path deviation, are reported either way.
    """
    kp, corners, soles = _fk_frames(rob, traj)
    fps = traj.fps
    valid = traj.status < STATUS_FAILED
    out: dict[str, Any] = {}
    h = rob.rest.height
    if traj.reference is not None:
        err = np.linalg.norm(kp - traj.reference, axis=2)[valid] * 1000      # (T', K) mm
        e = err.ravel()
        out["keypoint_error_mm"] = {"median": round(_pct(e, 50), 2), "p95": round(_pct(e, 95), 2),
                                    "max": round(float(e.max(initial=0)), 2),
                                    "per_keypoint_median": {n: round(_pct(err[:, i], 50), 2)
                                                            for i, n in enumerate(traj.reference_names)},
                                    "per_keypoint_p95": {n: round(_pct(err[:, i], 95), 2)
                                                         for i, n in enumerate(traj.reference_names)}}
        out["keypoint_error_frac_height"] = {
            "median": round(_pct(e, 50) / 1000 / h, 4), "p95": round(_pct(e, 95) / 1000 / h, 4),
            "per_keypoint_median": {n: round(_pct(err[:, i], 50) / 1000 / h, 4)
                                    for i, n in enumerate(traj.reference_names)}}
        out["keypoint_error_median_frac_height"] = round(_pct(e, 50) / 1000 / h, 4)
        names = list(traj.reference_names)
        if rob.cfg.root_keypoint in names and len(names) > 1:
            r = names.index(rob.cfg.root_keypoint)
            rel_kp, rel_ref = kp - kp[:, r:r + 1], traj.reference - traj.reference[:, r:r + 1]
            pose = np.delete(np.linalg.norm(rel_kp - rel_ref, axis=2), r, axis=1)[valid].ravel() * 1000
            out["pose_error_mm"] = {"median": round(_pct(pose, 50), 2), "p95": round(_pct(pose, 95), 2),
                                    "max": round(float(pose.max(initial=0)), 2)}
            out["pose_error_median_frac_height"] = round(_pct(pose, 50) / 1000 / h, 4)
            dev = np.linalg.norm((kp[:, r, :2] - traj.reference[:, r, :2])[valid], axis=1) * 1000
            out["path_deviation_mm"] = {"median": round(_pct(dev, 50), 2), "max": round(float(dev.max(initial=0)), 2),
                                        "final": round(float(dev[-1]) if len(dev) else 0.0, 2)}
    lo, hi = rob.lower, rob.upper
    tol = 1e-6
    viol = (traj.q < lo - tol) | (traj.q > hi + tol)
    near = (traj.q - lo < LIMIT_NEAR * (hi - lo)) | (hi - traj.q < LIMIT_NEAR * (hi - lo))
    out["joint_limit_violations"] = int(viol.sum())
    out["near_limit_fraction"] = {n: round(float(near[:, i].mean()), 3) for i, n in enumerate(traj.joint_names)
                                  if near[:, i].mean() > 0}
    vmax = rob.cfg.max_speed_rad_s
    acc_bound = 4.1 / 0.045      # stall torque / rotor armature: no faster even unloaded [rad/s^2]
    v = np.diff(traj.q, axis=0) * fps
    a = np.diff(traj.q, 2, axis=0) * fps ** 2
    j = np.diff(traj.q, 3, axis=0) * fps ** 3
    out["speed"] = {"max_rad_s": round(float(np.abs(v).max(initial=0)), 3), "bound_rad_s": vmax,
                    "p95_rad_s": round(_pct(np.abs(v), 95), 3)}
    out["speed_violations"] = int((np.abs(v) > vmax * (1 + 1e-6)).sum())
    out["acceleration"] = {"max_rad_s2": round(float(np.abs(a).max(initial=0)), 2), "bound_rad_s2": round(acc_bound, 1),
                           "over_bound": int((np.abs(a) > acc_bound).sum())}
    out["jerk_max_rad_s3"] = round(float(np.abs(j).max(initial=0)), 1)
    low = corners[..., 2].min(axis=2)                                        # (T, 2)
    in_contact = (low[:-1] < CONTACT_Z) & (low[1:] < CONTACT_Z)
    slide = np.linalg.norm(np.diff(soles[..., :2], axis=0), axis=2) * 1000   # (T-1, 2) mm/frame
    sk = slide[in_contact]
    out["skate_mm_per_frame"] = {"median": round(_pct(sk, 50), 3), "p95": round(_pct(sk, 95), 3),
                                 "max": round(float(sk.max(initial=0)), 3), "contact_pairs": int(in_contact.sum())}
    out["skate_median_mm_per_frame"] = out["skate_mm_per_frame"]["median"]
    out["penetration_max_mm"] = round(max(0.0, -float(low.min())) * 1000, 3)
    out["penetration_frames_over_5mm"] = int((low.min(axis=1) < -0.005).sum())
    if contact is not None:
        fl = contact & (low > FLOAT_Z)
        out["floating_frames"] = int(fl.any(axis=1).sum())
        out["floating_max_mm"] = round(float(np.where(contact, low, 0).max(initial=0)) * 1000, 2)
    out["self_collisions"], out["self_collision_frames"] = self_collisions(rob, traj)
    out["failed_frames"] = int((traj.status == STATUS_FAILED).sum())
    out["input_nan_frames"] = int((traj.status == STATUS_INPUT_NAN).sum())
    out["robot_height_m"] = round(h, 4)
    out["thresholds"] = dict(REPLANNED_THRESHOLDS if replanned_path else THRESHOLDS)
    out["verdict"] = verdict(out)
    return out


def verdict(q: dict[str, Any]) -> str:
    """One line: PASS/FAIL and each threshold (``q["thresholds"]``, default ``THRESHOLDS``) with its value."""
    parts, ok = [], True
    for key, bound in q.get("thresholds", THRESHOLDS).items():
        val = q.get(key)
        if val is None:
            continue
        good = val <= bound
        ok &= good
        parts.append(f"{key}={val}{'<=' if good else '>'}{bound}")
    return ("PASS" if ok else "FAIL") + ": " + ", ".join(parts)


def write_report(out_dir: str | os.PathLike, traj: JointTrajectory, rob: LoadedRobot, summary: dict[str, Any],
                 contact: np.ndarray | None = None) -> Path:
    """Write ``quality.json`` and PNG plots into ``out_dir``; returns the JSON path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kp, corners, soles = _fk_frames(rob, traj)
    t = np.arange(traj.n_frames) / traj.fps
    fig, ax = plt.subplots(figsize=(9, 4))
    if traj.reference is not None:
        err = np.linalg.norm(kp - traj.reference, axis=2) * 1000
        for i, n in enumerate(traj.reference_names):
            ax.plot(t, err[:, i], lw=0.8, label=n)
        ax.legend(fontsize=6, ncol=4)
    ax.set(xlabel="time [s]", ylabel="keypoint error [mm]", title="Keypoint position error")
    fig.tight_layout()
    fig.savefig(out / "keypoint_error.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    span = rob.upper - rob.lower
    ax[0].plot(t, (traj.q - rob.lower) / span, lw=0.8)
    ax[0].axhspan(0, LIMIT_NEAR, color="r", alpha=0.1)
    ax[0].axhspan(1 - LIMIT_NEAR, 1, color="r", alpha=0.1)
    ax[0].set(ylabel="q within range [0..1]", title="Joint positions (normalised to range)")
    v = np.abs(np.diff(traj.q, axis=0)) * traj.fps
    ax[1].plot(t[1:], v, lw=0.8)
    ax[1].axhline(rob.cfg.max_speed_rad_s, color="r", ls="--", label="speed bound")
    ax[1].set(xlabel="time [s]", ylabel="|q dot| [rad/s]")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out / "joints.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    low = corners[..., 2].min(axis=2) * 1000
    for s, name in enumerate(("left", "right")):
        ax[0].plot(t, low[:, s], label=f"{name} lowest corner")
        if contact is not None:
            ax[0].fill_between(t, -5, 0, where=contact[:, s], alpha=0.15, step="mid")
    ax[0].axhline(0, color="k", lw=0.5)
    ax[0].set(ylabel="foot height [mm]", title="Feet: height and horizontal speed")
    ax[0].legend()
    slide = np.linalg.norm(np.diff(soles[..., :2], axis=0), axis=2) * 1000
    ax[1].plot(t[1:], slide)
    ax[1].set(xlabel="time [s]", ylabel="sole xy step [mm/frame]")
    fig.tight_layout()
    fig.savefig(out / "feet.png", dpi=100)
    plt.close(fig)
    path = out / "quality.json"
    save_json(path, summary)
    return path
