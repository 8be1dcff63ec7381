"""Balance-mode gait shaping for the per-frame re-solve (``retarget.window.balance_pass``).

``support_phases`` plans the weight shift onto the stance foot ``SHIFT_S`` before lift-off and
keeps it until ``SHIFT_S`` after touch-down; ``swing_clearance`` is a minimum swing-foot height
profile; ``plan_footsteps`` holds the stance feet on footholds and plans the swing paths; ``flat_feet`` replaces the toe targets by those of a flat foot; ``balance_speed_bounds``
is the per-joint step bound of the re-solve (``[balance] leg_max_speed_rad_s`` on the legs).
The dynamic gait (the default plan) adds ``zmp_reference`` (the ZMP reference of the preview QP)
and ``open_double_support`` (a double support between two single supports that touch).
"""
from __future__ import annotations

import numpy as np

from parco.cleanup import true_runs
from retarget.robot_model import LoadedRobot
from retarget.scaling import Targets

SHIFT_S = 0.2           # weight shift done / held this long before lift-off and after touch-down [s]
FLAT_FEET = True        # balance mode: toe targets of a flat foot (see ``flat_feet``)
SWING_CLEARANCE_M = 0.025  # peak of the minimum swing-foot height profile [m]


def flat_feet(rob: LoadedRobot, tg: Targets) -> Targets:
    """Targets with each toe keypoint where a flat foot puts it (ankle target + the rest
    ankle -> toe offset turned to the foot heading).  The human swing foot pitches (heel strike,
    toe off); the robot's stance rows force the foot flat, so on touch-down the ankle would snap
    flat within a frame or two and the lagging servo lands the foot on its toe or heel edge."""
    import dataclasses

    pos = tg.pos.copy()
    for side in ("L", "R"):
        names = (f"{side}_ankle", f"{side}_foot")
        if not all(n in tg.names for n in names):
            continue
        ka, kt = (tg.names.index(n) for n in names)
        off = rob.rest.pos[kt] - rob.rest.pos[ka]
        s = 0 if side == "L" else 1
        pos[:, kt] = pos[:, ka] + np.einsum("tij,j->ti", tg.foot_rot[:, s], off)
    return dataclasses.replace(tg, pos=pos)


LEG_JOINT_KEYS = ("hip", "knee", "ank")


def balance_speed_bounds(rob: LoadedRobot, fps: float, contact: np.ndarray | None = None) -> np.ndarray:
    """Per-frame step bound [rad]: ``balance.leg_max_speed_rad_s`` on hip/knee/ankle joints
    (the servos keep torque for the load; lift-off snaps are spread over more frames), the
    config's ``max_speed_rad_s`` elsewhere: (n,).  With ``contact`` (T, 2): (T, n), and the
    lower bound only on the legs whose foot is on the ground at t or t-1 -- an unloaded swing
    leg keeps the full servo bound (at 2.5 rad/s a human-length swing lags its path by 15-25 mm
    and lands off its foothold)."""
    cfg = rob.cfg
    full = cfg.max_speed_rad_s / fps
    dq = np.full(rob.n, full)
    leg = cfg.balance.leg_max_speed_rad_s
    side = np.full(rob.n, -1)
    if leg > 0:
        for i, name in enumerate(rob.joint_names):
            if any(k in name for k in LEG_JOINT_KEYS):
                dq[i] = min(dq[i], leg / fps)
                side[i] = 0 if name.startswith(("l_", "L_", "left")) else 1 if name.startswith(("r_", "R_", "right")) else -1
    if contact is None:
        return dq
    T = len(contact)
    out = np.tile(dq, (T, 1))
    loaded = contact.copy()
    loaded[1:] |= contact[:-1]
    for i in np.flatnonzero(side >= 0):
        out[~loaded[:, side[i]], i] = full
    return out


def swing_lift(s: np.ndarray) -> np.ndarray:
    """Swing height profile over the swing phase ``s`` in [0, 1], peak 1 at s = 0.5: ``(1 - cos 2 pi s) / 2``,
    zero vertical speed at lift-off and touch-down (a ``sin(pi s)`` profile lands the lagging foot
    with speed, on an edge, and the robot rocks onto it)."""
    return 0.5 * (1.0 - np.cos(2.0 * np.pi * s))


def swing_clearance(contact: np.ndarray, height_m: float | None = None) -> np.ndarray:
    """(T, 2) minimum sole-corner height [m] per frame: ``height_m * sin(pi * phase)`` over each
    swing phase (0 on stance frames).  The position servos sag and lag by 0.05-0.1 rad, which
    drops an unconstrained swing foot (human swing ~15 mm at robot scale) onto the floor.
    Shape: ``swing_lift``."""
    T = len(contact)
    height_m = SWING_CLEARANCE_M if height_m is None else height_m
    out = np.zeros((T, 2))
    for s in range(2):
        t = 0
        while t < T:
            if contact[t, s]:
                t += 1
                continue
            e = t
            while e < T and not contact[e, s]:
                e += 1
            n = e - t
            out[t:e, s] = height_m * swing_lift((np.arange(n) + 1) / (n + 1))
            t = e
    return out


def support_phases(contact: np.ndarray, fps: float, shift_s: float | None = None) -> np.ndarray:
    """(T, 2) contact mask for the balance plan: double-support frames within ``shift_s`` of a
    single-support phase are planned on the stance foot alone, so the COM is over it before the
    swing foot lifts and stays there until the swing foot has landed (the servos lag ~50 ms)."""
    k = int(np.ceil((SHIFT_S if shift_s is None else shift_s) * fps))
    single = contact.sum(axis=1) == 1
    out = contact.copy()
    ss = np.flatnonzero(single)
    if ss.size == 0 or k == 0:
        return out
    for t in np.flatnonzero(contact.all(axis=1)):
        d = np.abs(ss - t)
        i = int(np.argmin(d))
        if d[i] <= k:
            stance = contact[ss[i]]
            out[t] = stance
    return out


FOOTSTEPS = True        # balance mode: stance feet held on planned footsteps, swing feet on a planned path
SWING_TARGET_M = 0.03   # peak sole height of the planned swing path [m] (hard minimum: SWING_CLEARANCE_M)


def _yaw_rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


def limit_steps(steps: list[list[tuple]], T: int, fwd_max: float | None = None,
                lat_max: float | None = None) -> tuple[list[list[tuple]], np.ndarray]:
    """Footholds within the robot's reach.  ``steps[s]``: foot s's stance phases
    ``(start, end, xy, yaw)`` (human footholds at robot scale).  In touch-down order, each new
    foothold is measured in the frame of the other foot's current foothold and clamped to
    ``|forward| <= fwd_max``, ``|lateral| <= lat_max``; everything after it moves with it.
    Returns the clamped steps and ``shift`` (T, 2) [m]: how far the body's targets move (linear
    between touch-downs, so the pelvis travels with the shortened steps)."""
    fwd_max = STEP_FWD_MAX_M if fwd_max is None else fwd_max
    lat_max = STEP_LAT_MAX_M if lat_max is None else lat_max
    out = [list(x) for x in steps]
    order = sorted((st[0], s, i) for s in range(2) for i, st in enumerate(steps[s]))
    cur: dict[int, tuple] = {}              # foot -> its planned step now
    delta = np.zeros(2)
    knots = [(0, np.zeros(2))]
    for a, s, i in order:
        a_, e_, p, yaw = steps[s][i]
        o = cur.get(1 - s)
        if a == 0 or o is None:
            cur[s] = (a_, e_, p, yaw)
            continue
        cand = p + delta
        R = _yaw_rot(o[3])[:2, :2]
        v = R.T @ (cand - o[2])
        v = np.array([np.clip(v[0], -fwd_max, fwd_max), np.clip(v[1], -lat_max, lat_max)])
        q = o[2] + R @ v
        delta = q - p
        out[s][i] = (a_, e_, q, yaw)
        cur[s] = out[s][i]
        knots.append((a, delta.copy()))
    kt = np.array([k[0] for k in knots], float)
    kv = np.array([k[1] for k in knots])
    t = np.arange(T, dtype=float)
    shift = np.stack([np.interp(t, kt, kv[:, c]) for c in range(2)], axis=1)
    return [[tuple(x) for x in f] for f in out], shift


STEP_FWD_MAX_M = 0.10   # balance mode: a foothold at most this far ahead of / behind the other foot [m] (0.07 and 0.12 pass the same corpus sample)
STEP_LAT_MAX_M = 0.12   # ... and at most this far to its side (rest stance 0.105; leg reach ~0.1-0.15 m from a crouched hip;
                        # 0.14 until session 4: a generated walk that turns where it stops lands 14 cm wide and rolls off)


def plan_footsteps(rob: LoadedRobot, tg: Targets, kp: np.ndarray, feet: np.ndarray, soles: np.ndarray,
                   swing_height_m: float | None = None, limit: bool = True):
    """Footstep plan of the balance mode from a per-frame solution (``kp`` (T, K, 3) keypoints,
    ``feet`` (T, 2, 9) foot rotations, ``soles`` (T, 2, 3), all of that solution).

    Each stance phase of ``tg.contact`` becomes one footstep: the sole xy where that solution put
    it (the human's landing spot at robot scale) and the foot's mean heading over the phase,
    flat on the floor.  Between two footsteps the swing sole follows a minimum-jerk path in xy and
    heading with a ``swing_height_m * swing_lift(s)`` lift, flat.  Returns ``(targets, anchors,
    feet_plan, soles_plan)``: the targets with the ankle/toe keypoints and foot headings of that
    plan, ``anchors`` (T, 2, 2) sole xy to hold on stance frames (NaN elsewhere), and the planned
    foot rotations (T, 2, 9) and soles (T, 2, 3) (the support polygons of the COM plan), and
    ``shift`` (T, 2): how far ``limit_steps`` moved the body (the upper-body keypoint targets are
    moved by it; the caller moves its COM reference too).

    A walking engineer's order: footholds first, the COM planned over them, the IK holds both.
    Without it the COM-tracking re-solve moves the stance feet 20-35 mm (the shifted pelvis
    pulls the legs), so the planned COM is no longer over the foot the robot stands on."""
    import dataclasses

    h = SWING_TARGET_M if swing_height_m is None else swing_height_m
    T = len(kp)
    pos = tg.pos.copy()
    frot = tg.foot_rot.copy()
    anchors = np.full((T, 2, 2), np.nan)
    feet_plan = feet.copy()
    soles_plan = soles.copy()
    all_steps = []
    for s in range(2):
        steps = []
        for a, e in true_runs(tg.contact[:, s]):
            p = np.median(soles[a:e, s, :2], axis=0)
            hx = feet[a:e, s, [0, 3]].sum(axis=0)
            steps.append((a, e, p, float(np.arctan2(hx[1], hx[0]))))
        all_steps.append(steps)
    shift = np.zeros((T, 2))
    if limit:
        all_steps, shift = limit_steps(all_steps, T)
        feet_idx = {tg.names.index(f"{sd}_{k}") for sd in ("L", "R") for k in ("ankle", "foot")
                    if f"{sd}_{k}" in tg.names}
        for k in range(len(tg.names)):
            if k not in feet_idx:
                pos[:, k, :2] += shift
    for s, side in enumerate(("L", "R")):
        idx = [tg.names.index(n) for n in (f"{side}_ankle", f"{side}_foot") if n in tg.names]
        steps = all_steps[s]
        if not steps:
            continue
        # keypoint offsets from the sole in a yaw-only foot frame (from the solution's stance frames)
        st = np.flatnonzero(tg.contact[:, s])
        offs = []
        for k in idx:
            o = []
            for t in st:
                hx = feet[t, s, [0, 3]]
                R = _yaw_rot(float(np.arctan2(hx[1], hx[0])))
                o.append(R.T @ (kp[t, k] - soles[t, s]))
            offs.append(np.median(np.array(o), axis=0))
        path_p = np.zeros((T, 3))
        path_yaw = np.zeros(T)
        for i, (a, e, p, yaw) in enumerate(steps):
            path_p[a:e, :2], path_yaw[a:e] = p, yaw
            anchors[a:e, s] = p
            if i == 0 and a > 0:     # the clip starts in swing: land on the first foothold from there
                w = _min_jerk(np.arange(a) / a)
                p_start = soles[0, s, :2] + shift[0]
                path_p[:a, :2] = p_start[None] + w[:, None] * (p - p_start)[None]
                path_p[:a, 2] = soles[0, s, 2] * (1 - w)
                path_yaw[:a] = yaw
            if i + 1 < len(steps):
                b, _, p1, yaw1 = steps[i + 1]
                n = b - e + 1
                sgrid = (np.arange(1, n) / n)
                w = _min_jerk(sgrid)
                dyaw = (yaw1 - yaw + np.pi) % (2 * np.pi) - np.pi
                path_p[e:b, :2] = p[None] + w[:, None] * (p1 - p)[None]
                path_p[e:b, 2] = h * swing_lift(sgrid)
                path_yaw[e:b] = yaw + w * dyaw
            else:                    # after the last stance: keep the solution's path
                path_p[e:, :2] = soles[e:, s, :2] + shift[e:]
                path_p[e:, 2] = soles[e:, s, 2]
                path_yaw[e:] = yaw
        first = 0
        last = steps[-1][1]
        for t in range(first, last):
            R = _yaw_rot(path_yaw[t])
            frot[t, s] = R
            feet_plan[t, s] = R.reshape(-1)
            soles_plan[t, s] = path_p[t]
            for k, o in zip(idx, offs):
                pos[t, k] = path_p[t] + R @ o
    return dataclasses.replace(tg, pos=pos, foot_rot=frot), anchors, feet_plan, soles_plan, shift


CROUCH_M = 0.02         # balance mode, stepping clips: pelvis this far below its straight-leg height [m]
CROUCH_SMOOTH_S = 2.0   # ... following the human's pelvis height averaged over this long [s]
BEND_KNEES = True       # stepping clips: knee targets from the hip and ankle targets (``bend_knees``)
KNEE_SHARE = 0.5        # knee targets move by this fraction of the pelvis shift


def crouch(rob: LoadedRobot, tg: Targets, depth_m: float | None = None, fps: float = 20.0) -> tuple[Targets, np.ndarray]:
    """Targets of a crouched walk at constant pelvis height: every upper-body keypoint target is
    shifted vertically (``dz`` per frame, knees by ``KNEE_SHARE * dz``, feet untouched) so that
    the pelvis target follows the human's pelvis height averaged over ``CROUCH_SMOOTH_S`` (squats
    and slow height changes kept, the per-step bob removed), at most ``depth_m`` below the robot's
    straight-leg pelvis height (a lower hip also reaches further).

    Small servo humanoids walk with bent knees at a constant height: the human pelvis bob
    (15-40 mm at robot scale) otherwise drives both knees at the leg speed bound in every step,
    the straight stance knee cannot absorb the servo sag, and the cart-table model (constant COM
    height) does not hold.  Returns (targets, dz (T,) [m])."""
    import dataclasses

    depth = CROUCH_M if depth_m is None else depth_m
    names = tg.names
    root = names.index(rob.cfg.root_keypoint)
    ankles = [names.index(n) for n in ("L_ankle", "R_ankle") if n in names]
    sole_z = float(np.mean([rob.rest.pos[k, 2] for k in ankles])) - rob.rest.ankle_height if ankles else 0.0
    zh = tg.pos[:, root, 2]
    n = max(1, min(len(zh), int(round(CROUCH_SMOOTH_S * fps))))
    pad = np.concatenate([np.repeat(zh[:1], n // 2), zh, np.repeat(zh[-1:], n - 1 - n // 2)])
    slow = np.convolve(pad, np.ones(n) / n, mode="valid")          # the human's slow height changes
    z_target = np.minimum(float(rob.rest.pos[root, 2] - sole_z) - depth, slow)
    dz = z_target - zh
    pos = tg.pos.copy()
    for k, n in enumerate(names):
        if n.endswith(("_ankle", "_foot")):
            continue
        pos[:, k, 2] += (KNEE_SHARE if n.endswith("_knee") else 1.0) * dz
    return dataclasses.replace(tg, pos=pos), dz


def shift_body(tg: Targets, d: np.ndarray, knee_share: float | None = None) -> Targets:
    """Targets with every keypoint except the feet moved horizontally by ``d`` (T, 2) [m], the knees
    by ``knee_share * d``.  The balance pass moves the body's targets with the planned COM so that
    the keypoint costs agree with the COM plan instead of pulling the pelvis (and through it the
    swing leg) back towards the human's unbalanced pose."""
    import dataclasses

    share = KNEE_SHARE if knee_share is None else knee_share
    pos = tg.pos.copy()
    for k, n in enumerate(tg.names):
        if n.endswith(("_ankle", "_foot")):
            continue
        pos[:, k, :2] += (share if n.endswith("_knee") else 1.0) * d
    return dataclasses.replace(tg, pos=pos)


def bend_knees(rob: LoadedRobot, tg: Targets) -> Targets:
    """Knee targets where a two-link leg (the robot's hip -> knee -> ankle keypoint lengths) puts
    them between the hip and ankle targets, bent forward along the foot heading.  The human's
    knees (a nearly straight walking leg) pull the robot's knees straight and the pelvis up
    against the crouch: measured, a 20 mm crouch target left the stance knee at its straight
    limit and the swing foot 15 mm above the floor one frame before touch-down."""
    import dataclasses

    pos = tg.pos.copy()
    names = tg.names
    for s, side in enumerate(("L", "R")):
        try:
            kh, kk, ka = (names.index(f"{side}_{j}") for j in ("hip", "knee", "ankle"))
        except ValueError:
            continue
        l1 = float(np.linalg.norm(rob.rest.pos[kk] - rob.rest.pos[kh]))
        l2 = float(np.linalg.norm(rob.rest.pos[ka] - rob.rest.pos[kk]))
        H, A = pos[:, kh], pos[:, ka]
        u = A - H
        d = np.linalg.norm(u, axis=1, keepdims=True)
        u = u / np.maximum(d, 1e-9)
        fwd = tg.foot_rot[:, s, :, 0]                                   # foot heading
        fwd = fwd - np.sum(fwd * u, axis=1, keepdims=True) * u          # perpendicular to hip -> ankle
        fwd = fwd / np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
        dd = np.clip(d, abs(l1 - l2) + 1e-6, l1 + l2)
        a = (l1 ** 2 - l2 ** 2 + dd ** 2) / (2 * dd)
        h = np.sqrt(np.maximum(l1 ** 2 - a ** 2, 0.0))
        pos[:, kk] = H + a * u + h * fwd
    return dataclasses.replace(tg, pos=pos)


# --- dynamic gait (the default of the balance mode; the static plan above is its fallback) ---------
ZMP_ROLL_M = 0.01       # the ZMP reference rolls heel -> toe over a stance phase, +-this from the sole centre [m]
ZMP_ROLL_FULL_S = 0.6   # ... over a stance of at most this long; a longer one rolls less (same speed: a
                        # one-leg stand settles over the sole centre)
ZMP_RAMP_S = 0.3        # the first / last weight shift of a walk: mid-stance -> stance foot over at most this long [s]


def zmp_reference(feet: np.ndarray, soles: np.ndarray, contact: np.ndarray, fps: float,
                  roll_m: float | None = None, ramp_s: float | None = None) -> np.ndarray:
    """(T, 2) ZMP reference of the dynamic gait over the planned footholds (``feet`` (T, 2, 9)
    rotations, ``soles`` (T, 2, 3) sole centres, ``contact`` (T, 2) the support of every frame).

    Single support: the stance sole centre, moved from ``-roll_m`` to ``+roll_m`` along the foot
    heading over the phase (heel -> toe; less in a stance longer than ``ZMP_ROLL_FULL_S``).  Double support between two single supports: linear
    from where the last one ended to where the next one starts (the weight moves to the landed
    foot while both are down).  Double support before the first / after the last single
    support: the midpoint of the soles, ramped to / from the stance foot over the last / first
    ``ramp_s`` of it.  NaN on flight frames (no support: no target)."""
    roll = ZMP_ROLL_M if roll_m is None else roll_m
    k = max(1, int(round((ZMP_RAMP_S if ramp_s is None else ramp_s) * fps)))
    T = len(contact)
    ref = np.full((T, 2), np.nan)
    both = contact.all(axis=1)
    ref[both] = 0.5 * (soles[both, 0, :2] + soles[both, 1, :2])
    code = contact[:, 0].astype(int) + 2 * contact[:, 1].astype(int)
    ss = []                                    # single-support runs (start, end)
    for s in range(2):
        for a, e in true_runs(code == (1 if s == 0 else 2)):
            n = e - a
            w = ((np.arange(n) + 0.5) / n * 2 - 1) * min(1.0, ZMP_ROLL_FULL_S * fps / n)   # -1 .. 1 over the phase
            hx = feet[a:e, s][:, [0, 3]]
            hx = hx / np.maximum(np.linalg.norm(hx, axis=1, keepdims=True), 1e-12)
            ref[a:e] = soles[a:e, s, :2] + (roll * w)[:, None] * hx
            ss.append((a, e))
    ss.sort()
    if not ss:
        return ref
    for (a0, e0), (a1, e1) in zip(ss[:-1], ss[1:]):        # between two steps
        if a1 > e0 and both[e0:a1].all():
            w = (np.arange(e0, a1) - (e0 - 1)) / (a1 - (e0 - 1))
            ref[e0:a1] = (1 - w)[:, None] * ref[e0 - 1] + w[:, None] * ref[a1]
    a, e = ss[0][0], ss[-1][1]
    n = min(k, a)                                          # first weight shift
    if n > 0 and both[a - n:a].all():
        w = (np.arange(1, n + 1) / (n + 1))[:, None]
        ref[a - n:a] = (1 - w) * ref[a - n:a] + w * ref[a]
    n = min(k, T - e)                                      # last one
    if n > 0 and both[e:e + n].all():
        w = (np.arange(n, 0, -1) / (n + 1))[:, None]
        ref[e:e + n] = (1 - w) * ref[e:e + n] + w * ref[e - 1]
    return ref


def open_double_support(contact: np.ndarray, fps: float, ds_s: float | None = None) -> np.ndarray:
    """(T, 2) contact of the dynamic gait: where one foot's single support runs into the other's
    with a double support shorter than ``ds_s`` (none, or the one-frame double support that
    ``ground_flight`` makes of a one-frame flight on the resampled clip), the landing foot lands
    earlier and the other lifts later until it lasts ``ds_s``, so the ZMP has a double support to
    move across instead of jumping from sole to sole in one frame (the landing servos lag
    ~50 ms).  Runs keep at least two frames of single support."""
    from retarget.retime import DYN_DS_MIN_S, _runs

    h = max(1, int(round((DYN_DS_MIN_S if ds_s is None else ds_s) * fps / 2)))
    out = contact.copy()
    runs = _runs(contact[:, 0].astype(int) + 2 * contact[:, 1].astype(int))     # (start, end, code)
    for i in range(1, len(runs)):
        prev = runs[i - 1]
        if runs[i][2] == 3 and i + 1 < len(runs):
            d0, d1, nxt = runs[i][0], runs[i][1], runs[i + 1]
        elif runs[i][2] != 3:
            d0 = d1 = runs[i][0]
            nxt = runs[i]
        else:
            continue
        if {prev[2], nxt[2]} != {1, 2}:
            continue
        old, new = (0, 1) if prev[2] == 1 else (1, 0)
        n = d1 - d0
        k0 = max(0, min(h - n // 2, d0 - prev[0] - 2))       # landing earlier, keeping 2 single-support frames
        k1 = max(0, min(h - (n - n // 2), nxt[1] - d1 - 2))  # lifting later
        out[d0 - k0:d0, new] = True
        out[d1:d1 + k1, old] = True
    return out


SETTLE_LAND_S = 0.3     # a clip cut mid-step: the swing foot is put down over this long [s] ...
SETTLE_HOLD_S = 0.5     # ... then both feet stand this long before the trajectory ends [s]
SETTLE_KNEE_SHARE = 0.5  # ... the swing knee drops by this fraction of the foot's drop


def settle_end(joints: np.ndarray, contact: np.ndarray, fps: float, land_s: float | None = None,
               hold_s: float | None = None) -> tuple[np.ndarray, int]:
    """Human joints (T, 22, 3), y up, of a clip that ends mid-step (``contact`` (T, 2): one foot on
    the floor in the last frame, in a clip that stands on each foot in turn) extended by a settle: the last pose is held
    while the swing foot's ankle and toe come down (minimum jerk over ``land_s``, horizontal
    position kept) to the stance foot's ankle and toe heights, then both feet stand ``hold_s``.
    Returns (joints, frames added); a clip ending on both feet or in flight, or one that never
    stands on each foot (a one-leg stand) is returned as it is (0 added).

    A generated walk cut at its length stops on one foot with the other in the air; the plan
    then ends in single support, the check holds that pose and the robot rolls off the stance
    foot's edge (measured: seed 0 of the walk-and-wave prompt, ``cop_on_edge`` 0.3 s before the
    end).  With the foot down the balance pass plans a last step onto it and the ZMP reference
    ramps to the middle of the feet (``zmp_reference``: the last weight shift)."""
    from parco.skeleton import SMPL22
    from retarget.retime import steps_on_each_foot

    c = np.asarray(contact, bool)
    if len(joints) < 2 or c[-1].sum() != 1 or not steps_on_each_foot(c):
        return joints, 0
    land = max(1, int(round((SETTLE_LAND_S if land_s is None else land_s) * fps)))
    hold = max(1, int(round((SETTLE_HOLD_S if hold_s is None else hold_s) * fps)))
    up = SMPL22.up_axis
    stance = 0 if c[-1, 0] else 1
    feet = (SMPL22.feet_left, SMPL22.feet_right)
    swing_knee = SMPL22.index("L_knee" if stance == 1 else "R_knee")
    last = joints[-1]
    tail = np.repeat(last[None], land + hold, axis=0)
    w = _min_jerk(np.r_[np.arange(1, land + 1) / land, np.ones(hold)])
    drop = 0.0
    for k_sw, k_st in zip(feet[1 - stance], feet[stance]):
        d = last[k_st, up] - last[k_sw, up]        # <= 0: the swing joint comes down to the stance one
        tail[:, k_sw, up] = last[k_sw, up] + w * d
        drop = min(drop, d)
    tail[:, swing_knee, up] = last[swing_knee, up] + SETTLE_KNEE_SHARE * w * drop
    return np.concatenate([joints, tail], axis=0), land + hold
