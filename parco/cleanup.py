"""Foot-contact cleanup of generated human motion: ``HumanMotion -> HumanMotion`` before retargeting.

Generated walks skate: the stance foot drifts 1-3 cm per frame with the body and is never
planted, so the retargeter (which anchors a robot sole where it lands) is asked to track a foot
that moves away from its anchor, and the balance mode cannot turn it into a gait.  This step
plants every stance foot and repairs the leg, leaving everything else as it was:

1. **Stance** per foot (``stance_mask``).  Evidence: the model's predicted contact channels
   (HumanML3D features, ``feature_layout.layout().contacts_left/right``: ankle and toe) when the
   motion carries them, else foot speed; always gated by toe height.  Hysteresis: a stance starts
   when the channel mean exceeds ``on`` (or the speed is under ``speed_m_s``) with the toe within
   ``height_m`` of the floor, and lasts while the channel mean stays above ``off`` (or the speed
   under ``2 * speed_m_s``) and the toe within ``1.5 * height_m``.  One-frame lifts are merged,
   stances shorter than ``min_stance_frames`` dropped.  Floor, toe height and foot speed are
   measured exactly as the retargeter measures them (``foot_measures``; the same toe/ankle
   joints, the 5th-percentile floor and the mid-foot horizontal speed as
   ``retarget.scaling.detect_contacts``), and the thresholds default to the default robot's
   ``[foot] contact_height_m / contact_speed_m_s``; ``parco.pipeline`` passes the robot's own.
   On the cleaned motion the retargeter's rule therefore sees every planted foot in contact.
2. **Lock**: each stance's ankle is held at its mean position over the stance (the skating
   foot is ahead of it at landing and behind it at lift-off, so the mean asks the leg for the
   least extra reach); the toe keeps the frame's foot length along the mean foot direction.
   End frames whose leg cannot reach that ankle with a heel raise of at most ``height_m`` are
   not stance (that foot has lifted off) and the mean is taken again (``_trim_to_reach``).
3. **Two-bone IK** on the human skeleton: hip fixed, knee placed in the plane of hip, new ankle
   and the original knee (the bend direction is kept; the body's forward axis when the leg was
   straight); thigh and shin keep their per-frame lengths exactly, and so does the foot outside
   stance.  A stance foot keeps the stance's mean foot length: decoded model output has no fixed
   bones (the foot length jitters by about +-1.5 cm from frame to frame), and a per-frame length
   would slide the planted toe by that much.  A target beyond reach is
   pulled back along the hip -> target line to a just-bent leg (counted as ``clamped`` frames).
4. **Blend**: the ankle correction at a stance's first/last frame fades out over ``blend_frames``
   swing frames (cosine), so lift-off and touch-down stay smooth.  Frames farther from any
   stance, the root, spine, head and arms are returned bit for bit.

``features`` are kept as the model produced them (the contact channels there are this step's
evidence); ``source`` records the cleanup.  Joint indices come from ``parco.skeleton``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from parco.errors import ParcoError
from parco.skeleton import SMPL22

__all__ = ["CleanupConfig", "CleanupReport", "clean_foot_contacts", "stance_mask", "foot_measures", "two_bone_ik",
           "support_distance"]

SIDES = ("left", "right")


class CleanupError(ParcoError):
    """The motion cannot be cleaned (not SMPL-22)."""


@dataclass(frozen=True)
class CleanupConfig:
    """Thresholds of the stance rule and the repair (human scale, metres and seconds)."""

    height_m: float = 0.05        # toe within this of the floor: may be stance (= default robot [foot] contact_height_m)
    speed_m_s: float = 0.35       # mid-foot slower than this: stance without channels (= [foot] contact_speed_m_s)
    on: float = 0.6               # contact-channel mean that starts a stance
    off: float = 0.4              # ... below which it ends (hysteresis)
    use_channels: bool = True     # use the model's contact channels when the motion has features
    min_stance_frames: int = 3    # shorter stances are not locked (0.15 s at 20 fps)
    blend_frames: int = 3         # swing frames over which a stance's correction fades out


@dataclass(frozen=True)
class CleanupReport:
    """What the cleanup did (JSON-able via ``to_dict``)."""

    evidence: str                 # "contact channels" or "foot speed"
    stance_frames: tuple[int, int]    # left, right
    stances: tuple[int, int]          # number of stance phases, left, right
    skate_before_m_s: float       # mean mid-foot horizontal speed between consecutive stance frames, before
    skate_after_m_s: float        # ... after
    max_correction_m: float       # largest ankle displacement applied
    frames_changed: int           # frames where any leg joint moved
    clamped_frames: int           # stance frames whose locked ankle was out of the leg's reach
    support_distance_m: float = 0.0   # mean pelvis distance from the planted feet (``support_distance``)

    def summary(self) -> str:
        return (f"feet planted ({self.evidence}): stance L {self.stance_frames[0]} / R {self.stance_frames[1]} frames "
                f"in {self.stances[0]}+{self.stances[1]} phases, skating {self.skate_before_m_s:.2f} -> "
                f"{self.skate_after_m_s:.2f} m/s, max correction {100 * self.max_correction_m:.1f} cm"
                + (f", {self.clamped_frames} frames out of reach" if self.clamped_frames else ""))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _leg(side: str) -> tuple[int, int, int, int]:
    """(hip, knee, ankle, toe) joint indices of one side."""
    p = "L_" if side == "left" else "R_"
    return tuple(SMPL22.index(p + n) for n in ("hip", "knee", "ankle", "foot"))  # type: ignore[return-value]


def foot_measures(joints: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) toe height above the floor [m] and (T, 2) mid-foot horizontal speed [m/s], left and right.

    Same measures as the retargeter's contact rule: floor = 5th percentile of the lower toe per
    frame; speed = the larger of the two neighbouring finite differences of the ankle-toe
    midpoint, in the horizontal plane."""
    up = SMPL22.up_axis
    flat = [a for a in range(3) if a != up]
    toes = [SMPL22.feet_left[1], SMPL22.feet_right[1]]
    floor = float(np.percentile(joints[:, toes, up].min(axis=1), 5))
    height = joints[:, toes, up] - floor
    speed = np.zeros((len(joints), 2))
    for s, (ankle, toe) in enumerate((SMPL22.feet_left, SMPL22.feet_right)):
        if len(joints) < 2:
            continue
        mid = 0.5 * (joints[:, ankle] + joints[:, toe])
        d = np.linalg.norm(np.diff(mid[:, flat], axis=0), axis=1) * fps
        speed[:, s] = np.maximum(np.r_[d[0], d], np.r_[d, d[-1]])
    return height, speed


def _channels(features: np.ndarray | None, n_frames: int) -> np.ndarray | None:
    """(T, 2) mean predicted contact of each foot's (ankle, toe) channels, or None."""
    from parco.feature_layout import layout

    lay = layout("humanml3d")
    if features is None or features.ndim != 2 or features.shape[1] != lay.dim or len(features) != n_frames:
        return None
    return np.stack([features[:, lay.contacts_left].mean(axis=1), features[:, lay.contacts_right].mean(axis=1)], 1)


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [start, stop) runs of True (also the retargeter's stance phases)."""
    m = np.r_[False, mask.astype(bool), False].astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def stance_mask(joints: np.ndarray, fps: float, features: np.ndarray | None = None,
                cfg: CleanupConfig = CleanupConfig()) -> tuple[np.ndarray, str]:
    """(T, 2) bool stance per foot (left, right) and the evidence used (see the module docstring)."""
    height, speed = foot_measures(joints, fps)
    chan = _channels(features, len(joints)) if cfg.use_channels else None
    T = len(joints)
    out = np.zeros((T, 2), bool)
    for s in range(2):
        if chan is not None:
            enter = (chan[:, s] > cfg.on) & (height[:, s] < cfg.height_m)
            stay = (chan[:, s] > cfg.off) & (height[:, s] < 1.5 * cfg.height_m)
        else:
            enter = (speed[:, s] < cfg.speed_m_s) & (height[:, s] < cfg.height_m)
            stay = (speed[:, s] < 2 * cfg.speed_m_s) & (height[:, s] < 1.5 * cfg.height_m)
        on = False
        for t in range(T):
            on = stay[t] if on else enter[t]
            out[t, s] = on
        # a one-frame lift between two stances is noise; then drop stances too short to plant
        for a, b in true_runs(~out[:, s]):
            if b - a == 1 and a > 0 and b < T:
                out[a, s] = True
        for a, b in true_runs(out[:, s]):
            if b - a < cfg.min_stance_frames:
                out[a:b, s] = False
    return out, ("contact channels" if chan is not None else "foot speed")


def two_bone_ik(hip: np.ndarray, knee: np.ndarray, ankle_target: np.ndarray, l1: np.ndarray, l2: np.ndarray,
                forward: np.ndarray, lift: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Knee and ankle (N, 3) with ``|knee - hip| = l1``, ``|ankle - knee| = l2`` and the ankle at
    ``ankle_target`` where reachable, else on the hip -> target line at the reach limit.

    The knee lies in the plane of hip, target and the original ``knee`` (its bend side is kept);
    ``forward`` (N, 3) is the bend direction when the original leg is straight.  With ``lift``
    a target beyond reach is first raised straight up (a heel raise: the foot stays where it is
    in the horizontal plane) when that brings it within reach.  Returns (knee, ankle, clamped
    mask: the target, raised if ``lift``, was out of reach)."""
    lo = np.abs(l1 - l2) * 1.0001 + 1e-9
    hi = (l1 + l2) * 0.9999
    d = np.linalg.norm(ankle_target - hip, axis=-1)
    if lift:
        up = SMPL22.up_axis
        flat = [a for a in range(3) if a != up]
        horiz = np.linalg.norm((ankle_target - hip)[:, flat], axis=-1)
        raise_ = (d > hi) & (horiz < hi)
        ankle_target = ankle_target.copy()
        ankle_target[raise_, up] = hip[raise_, up] - np.sqrt(hi[raise_] ** 2 - horiz[raise_] ** 2)
    v = ankle_target - hip
    d = np.linalg.norm(v, axis=-1)
    clamped = (d > hi) | (d < lo)
    dc = np.clip(d, lo, hi)
    u = v / np.maximum(d, 1e-12)[:, None]
    ankle = hip + u * dc[:, None]
    pole = knee - hip
    pole = pole - (pole * u).sum(-1, keepdims=True) * u
    fwd = forward - (forward * u).sum(-1, keepdims=True) * u
    n_pole = np.linalg.norm(pole, axis=-1, keepdims=True)
    n_fwd = np.linalg.norm(fwd, axis=-1, keepdims=True)
    pole = np.where(n_pole > 1e-4, pole / np.maximum(n_pole, 1e-12), fwd / np.maximum(n_fwd, 1e-12))
    cos_a = np.clip((l1 ** 2 + dc ** 2 - l2 ** 2) / (2 * l1 * dc), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a ** 2)
    new_knee = hip + l1[:, None] * (cos_a[:, None] * u + sin_a[:, None] * pole)
    return new_knee, ankle, clamped


def _forward(joints: np.ndarray) -> np.ndarray:
    """(T, 3) horizontal body forward from the hips (left x up)."""
    up = np.zeros(3)
    up[SMPL22.up_axis] = 1.0
    left = joints[:, SMPL22.index("L_hip")] - joints[:, SMPL22.index("R_hip")]
    f = np.cross(left, up)
    return f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)


def _blend_weights(n: int) -> np.ndarray:
    """Cosine fade 1 -> 0 over ``n`` frames (excluding both ends)."""
    k = np.arange(1, n + 1)
    return 0.5 * (1.0 + np.cos(np.pi * k / (n + 1)))


def _trim_to_reach(j0: np.ndarray, leg: tuple[int, int, int], a: int, b: int,
                   cfg: CleanupConfig) -> tuple[int, int] | None:
    """The stance [a, b) without its end frames whose leg cannot reach the locked ankle with a
    heel raise of at most ``height_m`` (that foot has lifted off); None when too little is left."""
    hip, knee, ankle = leg
    up = SMPL22.up_axis
    flat = [k for k in range(3) if k != up]
    for _ in range(8):
        if b - a < cfg.min_stance_frames:
            return None
        anchor = j0[a:b, ankle].mean(axis=0)
        reach = 0.9999 * (np.linalg.norm(j0[a:b, knee] - j0[a:b, hip], axis=-1)
                          + np.linalg.norm(j0[a:b, ankle] - j0[a:b, knee], axis=-1))
        horiz = np.linalg.norm(j0[a:b, hip][:, flat] - anchor[flat], axis=-1)
        low = j0[a:b, hip, up] - np.sqrt(np.maximum(reach ** 2 - horiz ** 2, 0.0))   # lowest reachable ankle
        bad = (horiz >= reach) | (low - anchor[up] > cfg.height_m)
        if not bad.any():
            break
        a0, b0 = a, b
        while a < b and bad[a - a0]:
            a += 1
        while b > a and bad[b - 1 - a0]:
            b -= 1
        if (a, b) == (a0, b0):     # out of reach mid-stance only: keep it (clamped)
            break
    return (a, b) if b - a >= cfg.min_stance_frames else None


def clean_foot_contacts(motion, cfg: CleanupConfig = CleanupConfig()):
    """Plant the stance feet of an SMPL-22 ``HumanMotion``; returns (cleaned motion, ``CleanupReport``)."""
    from parco.motion import HumanMotion

    if not isinstance(motion, HumanMotion) or motion.skeleton != SMPL22.name:
        got = motion.skeleton if isinstance(motion, HumanMotion) else type(motion).__name__
        raise CleanupError(f"foot cleanup needs an SMPL-22 HumanMotion, got {got!r}; "
                           f"pass a HumanML3D-skeleton motion or skip the cleanup")
    j0 = motion.joints
    T = len(j0)
    stance, evidence = stance_mask(j0, motion.fps, motion.features, cfg)
    out = j0.copy()
    fwd = _forward(j0)
    max_corr, clamped_total = 0.0, 0
    changed = np.zeros(T, bool)
    for s, side in enumerate(SIDES):
        hip, knee, ankle, toe = _leg(side)
        runs = [r for r in (_trim_to_reach(j0, (hip, knee, ankle), a, b, cfg) for a, b in true_runs(stance[:, s])) if r]
        stance[:, s] = False
        for a, b in runs:
            stance[a:b, s] = True
        if not runs:
            continue
        target = j0[:, ankle].copy()
        foot_dir = j0[:, toe] - j0[:, ankle]
        foot_len = np.linalg.norm(foot_dir, axis=-1)
        locked = np.zeros(T, bool)
        offset = np.zeros((T, 3))
        weight = np.zeros(T)
        for a, b in runs:
            anchor = j0[a:b, ankle].mean(axis=0)
            fd = (j0[a:b, toe] - j0[a:b, ankle]).mean(axis=0)
            target[a:b] = anchor
            foot_dir[a:b] = fd / max(np.linalg.norm(fd), 1e-12)
            foot_len[a:b] = foot_len[a:b].mean()
            locked[a:b] = True
            # fade the landing / lift-off corrections into the neighbouring swing frames
            w = _blend_weights(cfg.blend_frames)
            for k, wk in enumerate(w, start=1):
                for t, ref in ((a - k, a), (b - 1 + k, b - 1)):
                    if 0 <= t < T and not stance[t, s] and wk > weight[t]:
                        weight[t] = wk
                        offset[t] = anchor - j0[ref, ankle]
        blend = ~locked & (weight > 0)
        target[blend] = j0[blend, ankle] + weight[blend, None] * offset[blend]
        touched = locked | blend
        idx = np.flatnonzero(touched)
        l1 = np.linalg.norm(j0[idx, knee] - j0[idx, hip], axis=-1)
        l2 = np.linalg.norm(j0[idx, ankle] - j0[idx, knee], axis=-1)
        l3 = foot_len[idx]
        new_knee, new_ankle, clamped = two_bone_ik(j0[idx, hip], j0[idx, knee], target[idx], l1, l2, fwd[idx],
                                                   lift=True)
        # toe: the frame's foot length towards the locked toe (stance; a raised heel pitches the foot
        # about it) or along the original foot (blend)
        toe_at = target[idx] + l3[:, None] * foot_dir[idx]
        pivot = toe_at - new_ankle
        pivot /= np.maximum(np.linalg.norm(pivot, axis=-1, keepdims=True), 1e-12)
        dirs = np.where(locked[idx, None], pivot,
                        (j0[idx, toe] - j0[idx, ankle]) / np.maximum(l3, 1e-12)[:, None])
        out[idx, knee] = new_knee
        out[idx, ankle] = new_ankle
        out[idx, toe] = new_ankle + l3[:, None] * dirs
        max_corr = max(max_corr, float(np.linalg.norm(new_ankle - j0[idx, ankle], axis=-1).max(initial=0.0)))
        clamped_total += int((clamped & locked[idx]).sum())
        changed[idx] = True
    report = CleanupReport(
        evidence=evidence,
        stance_frames=(int(stance[:, 0].sum()), int(stance[:, 1].sum())),
        stances=(len(true_runs(stance[:, 0])), len(true_runs(stance[:, 1]))),
        skate_before_m_s=round(_interior_speed(j0, motion.fps, stance), 4),
        skate_after_m_s=round(_interior_speed(out, motion.fps, stance), 4),
        max_correction_m=round(max_corr, 4), frames_changed=int(changed.sum()), clamped_frames=clamped_total,
        support_distance_m=round(support_distance(out, stance), 4))
    source = (motion.source + " + " if motion.source else "") + "foot-contact cleanup"
    return dataclasses.replace(motion, joints=out, source=source), report


def support_distance(joints: np.ndarray, stance: np.ndarray) -> float:
    """Mean horizontal distance [m] of the pelvis from the feet on the ground: per frame, from the
    segment between the two stance ankles (double support), the stance ankle (single support) or
    the nearer ankle (no stance).  A static-balance measure of the human motion: a quasi-static
    robot gait keeps its centre of mass over the support, so the farther the human's pelvis is
    from it, the farther the balance-aware retargeter has to move the robot's body off the human
    reference (on generated walks, 0.087 m mean for clips that pass ``parco run``, 0.117 m for those
    that fail)."""
    up = SMPL22.up_axis
    flat = [a for a in range(3) if a != up]
    p = joints[:, SMPL22.index("pelvis")][:, flat]
    la = joints[:, SMPL22.feet_left[0]][:, flat]
    ra = joints[:, SMPL22.feet_right[0]][:, flat]
    ab = ra - la
    u = np.clip(((p - la) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    d_seg = np.linalg.norm(p - (la + u[:, None] * ab), axis=-1)
    d_l, d_r = np.linalg.norm(p - la, axis=-1), np.linalg.norm(p - ra, axis=-1)
    d = np.where(stance[:, 0] & stance[:, 1], d_seg,
                 np.where(stance[:, 0], d_l, np.where(stance[:, 1], d_r, np.minimum(d_l, d_r))))
    return float(d.mean()) if len(d) else 0.0


def _interior_speed(joints: np.ndarray, fps: float, stance: np.ndarray) -> float:
    """Mean mid-foot horizontal speed [m/s] between consecutive stance frames of the same foot."""
    up = SMPL22.up_axis
    flat = [a for a in range(3) if a != up]
    vals = []
    for s, (ankle, toe) in enumerate((SMPL22.feet_left, SMPL22.feet_right)):
        mid = 0.5 * (joints[:, ankle] + joints[:, toe])
        d = np.linalg.norm(np.diff(mid[:, flat], axis=0), axis=1) * fps
        both = stance[1:, s] & stance[:-1, s]
        vals.append(d[both])
    v = np.concatenate(vals)
    return float(v.mean()) if v.size else 0.0
