"""Servo sag compensation for the balance mode: position targets that account for the servos' stiffness.

A position servo with stiffness ``kp`` [N*m/rad] holding a static load torque ``tau`` settles
``tau / kp`` away from its target.  On this robot (XM430 model, kp 21.1) the stance hip and ankle
roll servos carrying the body in single support sag by 0.02-0.05 rad, which tilts the robot a
few degrees towards the swing side: the swing foot then flies 15-20 mm lower than planned, lands
early and pushes the robot over the stance foot's outer edge.  Dynamixel humanoid gaits
compensate this with joint offsets (e.g. the "hip roll swing" term of DARwIn-OP-style walking);
here it is computed from the model:

    tau = quasi-static joint torques of the planned pose: gravity bias of the floating-base model
          (zero velocity and acceleration) minus the foot wrenches that hold the base; in double
          support the load is shared by where the COM lies between the soles
    q_target = q_planned + tau / kp                          (clipped to ``max_offset_rad``)

The streamed targets therefore differ from the planned (physically expected) pose by at most
``max_offset_rad``; ``offset_summary`` reports how much.  Only ``mujoco`` model data is used (the
model the retargeter already loaded); gains come from the MJCF actuators.
"""
from __future__ import annotations

import numpy as np

from retarget.robot_model import LoadedRobot

MAX_OFFSET_RAD = 0.12
SMOOTH_FRAMES = 5       # moving-average length of the offsets [frames]
DYN_MAX_OFFSET_RAD = 0.2   # with the motion's own torques (``fps`` given, the dynamic gait): the damping
DYN_SMOOTH_FRAMES = 3      # feed-forward of a fast swing leg needs more, and less smoothing (measured:
                           # 0.12 rad / 5 frames fail 2 of 12 dynamic walks, 0.2 / 1 frame fails the
                           # kinematic ZMP check of the commanded targets on one)
GAIN = 1.0              # fraction of the predicted sag compensated
SKIP_KEYS: tuple[str, ...] = ()   # joints (name substrings) left uncompensated


def _mj():
    import mujoco

    return mujoco


def sag_offsets(rob: LoadedRobot, q: np.ndarray, base_pos: np.ndarray, base_quat: np.ndarray,
                contact: np.ndarray, max_offset_rad: float | None = None,
                load_point: np.ndarray | None = None, fps: float | None = None) -> np.ndarray:
    """(T, n) target offsets [rad] that cancel the static servo sag of the planned poses.

    ``q`` (T, n) planned joints, ``base_pos`` (T, 3), ``base_quat`` (T, 4) wxyz, ``contact`` (T, 2)
    feet (left, right) carrying load.  Frames without contact get no offset.  ``load_point``
    (T, 2): the point whose place between the soles shares a double support's load (default: the
    COM of the pose; a dynamic gait passes its planned ZMP).  With ``fps`` the torques are those
    of the planned motion, not of a static pose: ``M(q) qdd + bias(q, qd) - passive(qd)`` with
    ``qd``, ``qdd`` central differences of the poses (the feet take the base rows as before): in
    a dynamic gait the stance ankle carries ``m g (ZMP - ankle)``, not ``m g (COM - ankle)``, and
    the joint damping of the servo model lags a moving joint by ``damping qd / kp``.
    """
    mujoco = _mj()
    if max_offset_rad is None:
        max_offset_rad = MAX_OFFSET_RAD if fps is None else DYN_MAX_OFFSET_RAD
    m = rob.model
    d = mujoco.MjData(m)
    T, n = q.shape
    dof = np.array([m.jnt_dofadr[m.joint(name).id] for name in rob.joint_names])
    kp = np.zeros(n)
    for a in range(m.nu):
        j = m.actuator_trnid[a, 0]
        idx = np.flatnonzero(dof == m.jnt_dofadr[j])
        if idx.size:
            kp[idx[0]] = m.actuator_gainprm[a, 0]
    soles = [m.site(rob.cfg.foot.left_sole).id, m.site(rob.cfg.foot.right_sole).id]
    out = np.zeros((T, n))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    qpos = np.tile(m.qpos0, (T, 1))
    qpos[:, 0:3], qpos[:, 3:7] = base_pos, base_quat
    qpos[:, rob.joint_qpos.astype(int)] = q
    qvel = np.zeros((T, m.nv))
    qacc = np.zeros((T, m.nv))
    if fps is not None and T >= 3:
        v = np.zeros(m.nv)
        for t in range(1, T - 1):
            mujoco.mj_differentiatePos(m, v, 2.0 / fps, qpos[t - 1], qpos[t + 1])
            qvel[t] = v
        fwd = np.zeros((T, m.nv))               # one-sided differences for the acceleration
        for t in range(T - 1):
            mujoco.mj_differentiatePos(m, v, 1.0 / fps, qpos[t], qpos[t + 1])
            fwd[t] = v
        qacc[1:-1] = (fwd[1:-1] - fwd[:-2]) * fps
    Ma = np.zeros(m.nv)
    for t in range(T):
        if not contact[t].any():
            continue
        d.qpos[:] = qpos[t]
        d.qvel[:] = qvel[t]
        mujoco.mj_forward(m, d)
        bias = d.qfrc_bias.copy()                       # gravity (+ Coriolis with fps)
        if fps is not None:
            mujoco.mj_mulM(m, d, Ma, qacc[t])
            bias += Ma - d.qfrc_passive
        Js, share = [], []
        on = [s for s in range(2) if contact[t, s]]
        if len(on) == 2:     # double support: load shared by where the COM is between the soles
            p0, p1 = d.site_xpos[soles[0], :2], d.site_xpos[soles[1], :2]
            u = p1 - p0
            lp = d.subtree_com[1, :2] if load_point is None else load_point[t]
            a = float(np.clip((lp - p0) @ u / max(u @ u, 1e-12), 0.0, 1.0))
            shares = {0: 1.0 - a, 1: a}
        else:
            shares = {on[0]: 1.0}
        for s in on:
            mujoco.mj_jacSite(m, d, jp, jr, soles[s])
            Js.append(np.vstack([jp, jr]).copy())       # wrench (force, torque) at the sole centre
            share += [max(shares[s], 0.02)] * 6
        J = np.vstack(Js)                               # (6k, nv)
        # base rows: J_base^T w = bias_base (the feet hold the floating base); among the wrenches
        # that do, the one minimising sum |w_foot|^2 / share_foot
        Dh = np.sqrt(np.array(share))
        u, *_ = np.linalg.lstsq(J[:, :6].T * Dh, bias[:6], rcond=None)
        w = Dh * u
        tau = bias[dof] - J[:, dof].T @ w               # joint torques the servos must supply
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(kp > 0, tau / kp, 0.0)
        out[t] = np.clip(GAIN * off, -max_offset_rad, max_offset_rad)
    for i, name in enumerate(rob.joint_names):
        if any(k in name for k in SKIP_KEYS):
            out[:, i] = 0.0
    return smooth_offsets(out, SMOOTH_FRAMES if fps is None else DYN_SMOOTH_FRAMES)


def smooth_offsets(off: np.ndarray, frames: int) -> np.ndarray:
    """Centred moving average over ``frames`` (odd) frames, edges held: the load moves from foot
    to foot within a frame at lift-off / touch-down, the targets must not jump with it."""
    if frames <= 1 or len(off) < 2:
        return off
    h = frames // 2
    pad = np.concatenate([np.repeat(off[:1], h, 0), off, np.repeat(off[-1:], h, 0)])
    c = np.cumsum(np.concatenate([np.zeros((1, off.shape[1])), pad]), axis=0)
    return (c[frames:] - c[:-frames]) / frames


def offset_summary(off: np.ndarray, joint_names: tuple[str, ...] | list[str], q_cmd: np.ndarray | None = None,
                   fps: float = 20.0) -> dict:
    """JSON-able: largest offset, its joint, the RMS over all frames and joints [rad], and the
    fastest streamed target [rad/s] (the quality summary scores the planned pose)."""
    if off.size == 0:
        return {"max_rad": 0.0, "joint": None, "rms_rad": 0.0}
    k = int(np.argmax(np.abs(off).max(axis=0)))
    out = {"max_rad": round(float(np.abs(off).max()), 4), "joint": list(joint_names)[k],
           "rms_rad": round(float(np.sqrt(np.mean(off ** 2))), 4)}
    if q_cmd is not None and len(q_cmd) > 1:
        out["target_speed_max_rad_s"] = round(float(np.abs(np.diff(q_cmd, axis=0)).max() * fps), 3)
    return out
