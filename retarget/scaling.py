"""Human -> robot scaling: SMPL-22 joint positions (HumanML3D, y up) -> robot keypoint targets.

Steps, all vectorised over frames:

1. Axis change y-up -> MuJoCo z-up, a cyclic permutation that keeps handedness:
   ``(x, y, z)_mj = (z, x, y)_h``.  HumanML3D faces +Z with left +X, so the human then faces
   +x with left +y, like the robot.
2. Root: the root keypoint (pelvis) is scaled by ``s = robot leg length / human leg length``
   (hip -> knee -> ankle, measured on the robot MJCF at q = 0 and on the clip's median bones).
3. Keypoints rigidly attached to the torso body (found numerically by FK) are placed by the
   torso orientation target: ``p_k = p_root + R_torso* (r_k - r_root) * scale_k``, with ``r`` the
   robot's rest positions.  Every other keypoint keeps the human bone direction from its nearest
   mapped ancestor with the robot's segment length: ``p_k = p_parent + L_k * scale_k * u_h``.
4. A constant vertical shift puts the stance feet's ankle targets at the robot's ankle height.

Orientation targets are built from positions only (HumanML3D has no rotations): torso frame
from hips (left axis) and pelvis -> spine3 (up); foot headings from ankle -> toe.
Contacts come from the human feet: toe low and foot slow (thresholds in ``FootConfig``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parco.skeleton import SMPL22
from retarget import kinematics as kin
from retarget.config import RetargetConfig


def to_mujoco(joints_yup: np.ndarray) -> np.ndarray:
    """(..., 3) y-up positions -> z-up: ``(x, y, z)_mj = (z, x, y)_h``."""
    j = np.asarray(joints_yup, dtype=np.float64)
    return j[..., [2, 0, 1]]


@dataclass(frozen=True)
class RobotRest:
    """Robot keypoints at q = 0: positions (K, 3) [m], torso-rigidity flags, heights."""

    names: tuple[str, ...]
    pos: np.ndarray
    rigid: np.ndarray            # (K,) bool: keypoint fixed in the torso body frame
    torso_rot: np.ndarray        # (3, 3) torso body rotation at rest
    ankle_height: float          # ankle keypoint above the sole [m]
    leg_length: float            # hip -> knee -> ankle [m]
    height: float                # sole -> highest keypoint [m]


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 1e-9, v / np.maximum(n, 1e-12), fallback)


def torso_frames(left: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations with columns (forward, left, up) from left and up vectors (T, 3)."""
    y = _unit(left, np.array([0.0, 1.0, 0.0]))
    x = _unit(np.cross(y, up), np.array([1.0, 0.0, 0.0]))
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def yaw_frames(forward: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations about z whose x axis is the horizontal part of ``forward``."""
    f = forward.copy()
    f[..., 2] = 0.0
    x = _unit(f, np.array([1.0, 0.0, 0.0]))
    z = np.broadcast_to(np.array([0.0, 0.0, 1.0]), x.shape)
    return np.stack([x, np.cross(z, x), z], axis=-1)


@dataclass(frozen=True)
class Targets:
    """Everything the solver tracks, in the robot world frame (z up) at robot scale."""

    names: tuple[str, ...]
    pos: np.ndarray              # (T, K, 3) keypoint targets [m]
    torso_rot: np.ndarray        # (T, 3, 3)
    foot_rot: np.ndarray         # (T, 2, 3, 3) left, right: heading-only targets
    contact: np.ndarray          # (T, 2) bool, left, right
    scale: float                 # robot / human leg-length ratio
    human_height_m: float


def _parent_map(names: tuple[str, ...]) -> dict[str, str | None]:
    """Nearest mapped SMPL ancestor of each mapped keypoint."""
    out: dict[str, str | None] = {}
    for n in names:
        p = SMPL22.parents[SMPL22.index(n)]
        while p >= 0 and SMPL22.joint_names[p] not in names:
            p = SMPL22.parents[p]
        out[n] = SMPL22.joint_names[p] if p >= 0 else None
    return out


def detect_contacts(h: np.ndarray, fps: float, cfg: RetargetConfig) -> np.ndarray:
    """(T, 2) bool foot contacts from z-up human joints (T, 22, 3): toe low and foot slow.

    Toe height and foot speed are ``parco.cleanup.foot_measures`` (shared with the foot cleanup
    that plants generated feet before retargeting, so both read contact the same way)."""
    from parco.cleanup import foot_measures

    out = []
    height, speed = foot_measures(h[..., [1, 2, 0]], fps)     # z-up -> y-up (inverse of to_mujoco)
    for s in range(2):
        c = (height[:, s] < cfg.foot.contact_height_m) & (speed[:, s] < cfg.foot.contact_speed_m_s)
        # drop isolated single-frame flips
        if len(c) > 2:
            c[1:-1] = np.where((c[:-2] == c[2:]) & (c[1:-1] != c[:-2]), c[:-2], c[1:-1])
        out.append(c)
    return np.stack(out, axis=1)


def human_leg_length(h: np.ndarray) -> float:
    """Median hip -> knee -> ankle length of a clip (T, 22, 3) [m], averaged over both legs."""
    total = 0.0
    for hip, knee, ankle in (("L_hip", "L_knee", "L_ankle"), ("R_hip", "R_knee", "R_ankle")):
        a, b, c = (h[:, SMPL22.index(n)] for n in (hip, knee, ankle))
        total += float(np.median(np.linalg.norm(b - a, axis=1) + np.linalg.norm(c - b, axis=1)))
    return total / 2


def scale_motion(joints_yup: np.ndarray, fps: float, cfg: RetargetConfig, rest: RobotRest) -> Targets:
    """SMPL-22 joints (T, 22, 3) y-up [human m] -> robot targets (see the module docstring)."""
    h = to_mujoco(joints_yup)
    T = h.shape[0]
    names = cfg.keypoint_names
    ix = {n: SMPL22.index(n) for n in SMPL22.joint_names}
    s = rest.leg_length / max(human_leg_length(h), 1e-6)
    left = h[:, ix["L_hip"]] - h[:, ix["R_hip"]]
    up = h[:, ix["spine3"]] - h[:, ix["pelvis"]]
    torso = torso_frames(left, up) @ rest.torso_rot
    parents = _parent_map(names)
    k_of = {n: i for i, n in enumerate(names)}
    pos = np.zeros((T, len(names), 3))
    root = cfg.root_keypoint
    pos[:, k_of[root]] = h[:, ix[root]] * s
    r_root = rest.pos[k_of[root]]
    pending = [n for n in names if n != root]
    done = {root}
    while pending:
        progressed = False
        for n in list(pending):
            k = k_of[n]
            kp = cfg.keypoint(n)
            if rest.rigid[k]:
                local = rest.torso_rot.T @ (rest.pos[k] - r_root) * kp.scale   # in the torso body frame
                pos[:, k] = pos[:, k_of[root]] + np.einsum("tij,j->ti", torso, local)
            else:
                par = parents[n] or root
                if par not in done:
                    continue
                length = np.linalg.norm(rest.pos[k] - rest.pos[k_of[par]]) * kp.scale
                rest_dir = (rest.pos[k] - rest.pos[k_of[par]]) / max(length, 1e-9)
                u = _unit(h[:, ix[n]] - h[:, ix[par]], rest_dir)
                pos[:, k] = pos[:, k_of[par]] + length * u
            done.add(n)
            pending.remove(n)
            progressed = True
        if not progressed:   # parents missing from the map: fall back to uniform scaling
            for n in pending:
                pos[:, k_of[n]] = h[:, ix[n]] * s
            break
    contact = detect_contacts(h, fps, cfg)
    # ground shift: stance ankles at the robot's ankle height (or the lowest ankle when no contact)
    ankles = [k_of[n] for n in ("L_ankle", "R_ankle") if n in k_of]
    if ankles:
        z = pos[:, ankles, 2]
        stance = contact[:, : len(ankles)]
        ref = np.median(z[stance]) if stance.any() else z.min()
        pos[..., 2] += rest.ankle_height - ref
    fwd_l = h[:, ix["L_foot"]] - h[:, ix["L_ankle"]]
    fwd_r = h[:, ix["R_foot"]] - h[:, ix["R_ankle"]]
    foot_rot = np.stack([yaw_frames(fwd_l), yaw_frames(fwd_r)], axis=1)
    head_top = h[:, ix["head"], 2] - h[:, [ix["L_foot"], ix["R_foot"]], 2].min(axis=1)
    human_height = float(np.median(head_top)) + 0.1    # head joint sits ~0.1 m below the crown
    return Targets(names, pos, torso, foot_rot, contact, float(s), human_height)


def robot_rest(tree: kin.KinematicTree, qpos0: np.ndarray, points: list[tuple[int, np.ndarray]],
               torso_body: int, names: tuple[str, ...], sole_z: float, seed: int = 0) -> RobotRest:
    """Rest keypoints and torso rigidity of ``points`` = [(body id, local offset)] per keypoint."""
    pos, rot = kin.forward(tree, qpos0.tolist())
    rest = np.array([kin.point(pos, rot, b, off) for b, off in points], dtype=np.float64)
    r0 = np.array(rot[torso_body])
    local0 = (rest - np.array(pos[torso_body])) @ r0
    rng = np.random.default_rng(seed)
    rigid = np.ones(len(points), bool)
    for _ in range(3):
        q = qpos0.copy()
        q[7:] += rng.uniform(-0.5, 0.5, q.size - 7)
        p, r = kin.forward(tree, q.tolist())
        pts = np.array([kin.point(p, r, b, off) for b, off in points])
        local = (pts - np.array(p[torso_body])) @ np.array(r[torso_body])
        rigid &= np.linalg.norm(local - local0, axis=1) < 1e-9
    k = {n: i for i, n in enumerate(names)}
    legs = []
    for side in ("L", "R"):
        trio = [f"{side}_hip", f"{side}_knee", f"{side}_ankle"]
        if all(t in k for t in trio):
            a, b, c = (rest[k[t]] for t in trio)
            legs.append(np.linalg.norm(b - a) + np.linalg.norm(c - b))
    leg = float(np.mean(legs)) if legs else float(rest[:, 2].max() - sole_z) * 0.5
    ankle_h = float(np.mean([rest[k[a], 2] for a in ("L_ankle", "R_ankle") if a in k]) - sole_z) if legs else 0.0
    return RobotRest(names, rest, rigid, r0, ankle_h, leg, float(rest[:, 2].max() - sole_z))


__all__ = ["to_mujoco", "scale_motion", "robot_rest", "detect_contacts", "Targets", "RobotRest",
           "torso_frames", "yaw_frames", "human_leg_length"]
