"""Post-passes over a per-frame IK result: the balance-aware mode (``--balance``) and windowed smoothing.

(Balance mode for open-loop servos also uses ``retarget.retime`` -- slowing stepping clips --,
``retarget.gait`` -- weight-shift phases, swing clearance, flat feet, leg speed bounds -- and
``retarget.compliance`` -- static servo-sag compensation of the streamed targets.)

Balance (``balance_pass``): from the per-frame solution take the COM path and the support
polygon of every frame (stance feet where the IK put them, shrunk by ``cfg.balance.margin_m``);
a small QP (``retarget.solver.com_qp``) finds the COM path closest to it whose COM and cart-table
ZMP ``c - (z_c / g) c''`` stay inside the polygons (a preview over the whole clip, L1 slack so it
is always feasible); the per-frame IK is then re-run with a strong COM-tracking cost.  The robot
shifts its weight over the stance foot and slows COM accelerations; the changes are reported as
deviations from the human reference.  Clips with single support (stepping, walking, turning) are
walked on footholds planned first (``gait.plan_footsteps``, within reach), the body's and knees'
targets following the plan (``gait.crouch``, ``gait.shift_body``, ``gait.bend_knees``), and the COM
plan redone over the real landings when a foot misses its foothold (``FOOTHOLD_ITERATIONS``).  The
COM plan is either dynamic (``gait_plan="dynamic"``, the default: the QP tracks the ZMP reference
``gait.zmp_reference`` -- heel to toe under the stance foot, foot to foot across double support --
with the COM free, the ZMP preview control of the cart-table model over the whole clip; the servo
feed-forward uses the planned motion's torques, ``compliance.sag_offsets(fps=)``) or static
(``"static"``, the fallback: the COM carried from foot centre to foot centre, ``support_centre_path``,
kept inside the stance foot, ``SINGLE_MARGIN_M``).

Smoothing (``solve_windows``):

The clip is cut into windows of ``cfg.balance.window`` frames overlapping by a quarter (each
window keeps its first three quarters, the next one re-solves the rest, because the ZMP of a
frame needs the COM of the next); the last window is aligned to the end of the clip.  Each window is solved jointly by
``retarget.solver.WindowSolver`` starting from the per-frame solution; the two frames before the
window are fixed, so speed bounds, accelerations and ZMP differences are continuous across
windows.  Stance soles stay where the per-frame pass put them.  In balance mode a window whose
support constraints are infeasible is re-solved without them (``balance_relaxed_windows``); a
window that still fails keeps the per-frame solution (``window_failures``).

``support_margins`` measures, for any solution, how far the COM and the cart-table ZMP are inside
the support polygon (positive = inside) -- the same geometry the constraints use.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from retarget.robot_model import LoadedRobot
from retarget.scaling import Targets
from retarget.trajectory import STATUS_FAILED
from retarget import gait
from retarget.gait import balance_speed_bounds, flat_feet, support_phases, swing_clearance  # noqa: F401
from retarget.retime import ground_flight, resample, time_warp  # noqa: F401  (re-exported)

G = 9.81


def _copy(res: dict[str, Any]) -> dict[str, Any]:
    """Copy the arrays of a result dict (summaries are kept as they are)."""
    return {k: np.array(v, copy=True) if isinstance(v, np.ndarray) else v for k, v in res.items()}


def _eval(rob: LoadedRobot, x: np.ndarray, quats: np.ndarray):
    from retarget.solver import _quat_mat, features

    F = features(rob)
    soles, feet, com, kp = [], [], [], []
    for t in range(len(x)):
        out = F.fn(x[t], _quat_mat(quats[t]).reshape(-1))
        kp.append(np.asarray(out[0]))
        feet.append(np.asarray(out[2]))
        soles.append(np.asarray(out[4]))
        com.append(np.asarray(out[6]).ravel())
    return np.array(kp), np.array(feet), np.array(soles), np.array(com)


def cart_table_zmp(xy: np.ndarray, zc: float, fps: float) -> np.ndarray:
    """(T, 2) cart-table ZMP ``c - zc / g * c''`` of a (T, 2) COM path [m] at height ``zc``
    (central differences; the end frames count as unaccelerated)."""
    acc = np.zeros_like(xy)
    if len(xy) >= 3:
        acc[1:-1] = (xy[2:] - 2 * xy[1:-1] + xy[:-2]) * fps ** 2
    return xy - zc / G * acc


def support_margins(rob: LoadedRobot, feet: np.ndarray, soles: np.ndarray, com: np.ndarray,
                    contact: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """(T,) COM and cart-table ZMP margins [m] inside the support polygon (NaN in flight)."""
    T = len(com)
    zmp = cart_table_zmp(com[:, :2], float(np.mean(com[:, 2])), fps)
    hl, hw = rob.foot_half

    def margin(p, t):
        left, right = contact[t]
        if left and right:
            u = soles[t, 1, :2] - soles[t, 0, :2]
            L = np.linalg.norm(u) + 1e-12
            d = p - soles[t, 0, :2]
            along = u @ d / L
            perp = (-u[1] * d[0] + u[0] * d[1]) / L
            return min(along + hw, L + hw - along, hl - abs(perp))
        if left or right:
            s = 0 if left else 1
            fx, fy = feet[t, s, 0], feet[t, s, 3]
            d = p - soles[t, s, :2]
            lx, ly = fx * d[0] + fy * d[1], -fy * d[0] + fx * d[1]
            return min(hl - abs(lx), hw - abs(ly))
        return np.nan

    com_m = np.array([margin(com[t, :2], t) for t in range(T)])
    zmp_m = np.array([margin(zmp[t], t) for t in range(T)])
    return com_m, zmp_m


def support_halfplanes(rob: LoadedRobot, feet: np.ndarray, soles: np.ndarray, contact: np.ndarray,
                       margin: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per frame the support polygon as ``A c <= b`` (same geometry as ``support_margins``)."""
    hl, hw = rob.foot_half
    A, b = [], []
    for t in range(len(feet)):
        left, right = contact[t]
        if left and right:
            u = soles[t, 1, :2] - soles[t, 0, :2]
            L = np.linalg.norm(u) + 1e-12
            u = u / L
            v = np.array([-u[1], u[0]])
            o = soles[t, 0, :2]
            A.append(np.array([-u, u, v, -v]))
            b.append(np.array([hw - margin - u @ o, L + hw - margin + u @ o, hl - margin + v @ o, hl - margin - v @ o]))
        elif left or right:
            s = 0 if left else 1
            fx = np.array([feet[t, s, 0], feet[t, s, 3]])
            fx = fx / (np.linalg.norm(fx) + 1e-12)
            fy = np.array([-fx[1], fx[0]])
            o = soles[t, s, :2]
            A.append(np.array([fx, -fx, fy, -fy]))
            b.append(np.array([hl - margin + fx @ o, hl - margin - fx @ o, hw - margin + fy @ o, hw - margin - fy @ o]))
        else:
            A.append(np.zeros((0, 2)))
            b.append(np.zeros(0))
    return A, b


COM_WEIGHT = 2000.0     # COM tracking weight in the balance re-solve [1/m^2] (pelvis keypoint: 10)
SINGLE_MARGIN_M = 0.03  # COM margin in single support [m] (foot half-width 0.039: COM within 9 mm of the centre)
SHIFT_BODY = True       # stepping clips: the body's keypoint targets move with the planned COM (gait.shift_body)
STEP_CENTRE_WEIGHT = 20.0  # stepping clips: pull of the COM to ``support_centre_path`` (the human COM path: 1)
CENTRE_WEIGHT = 0.0     # pull of the planned COM to the stance-foot centre in single support (measured: 10, 100 worse)
FOOTHOLD_ITERATIONS = 3  # footholds re-planned from the solution while a stance sole misses its foothold ...
FOOTHOLD_TOL_M = 0.005   # ... by more than this [m]
DYN_ZMP_WEIGHT = 100.0  # dynamic gait: ZMP reference tracking weight of the preview QP [1/m^2] ...
DYN_REF_WEIGHT = 0.1    # ... pull to the per-frame COM path (shifted with the steps) ...
DYN_ACC_WEIGHT = 1e-4   # ... and COM acceleration penalty [s^4]
QP_ACC_WEIGHT = 0.1     # COM acceleration penalty of the preview QP (slow, early weight shifts: the
                        # lateral rocking mode of the position-servo stance is ~2 Hz, damping ratio ~0.4)


def support_centre_path(centre: np.ndarray, single: np.ndarray) -> np.ndarray:
    """(T, 2) COM targets of a static walk: the stance foot centre in (planned) single support
    (``centre`` rows there), linear in time between one stance foot and the next across each double
    support between two single supports; NaN (no target) before the first and after the last.
    The robot carries its COM from foot to foot in double support and stands over the stance foot
    while the other swings -- with the COM kept only just inside the polygon (the human path
    pushed to the nearest edge) it trails 4-6 cm behind the stance foot and the swing foot cannot
    reach a 7 cm step (measured)."""
    out = centre.copy()
    idx = np.flatnonzero(single)
    for a, b in zip(idx[:-1], idx[1:]):
        if b - a > 1:
            w = (np.arange(a + 1, b) - a) / (b - a)
            out[a + 1:b] = (1 - w)[:, None] * centre[a] + w[:, None] * centre[b]
    return out


def commanded_targets(rob: LoadedRobot, q_plan: np.ndarray, offsets: np.ndarray, fps: float) -> np.ndarray:
    """The streamed targets of a plan: ``q_plan + offsets`` (the servo feed-forward) inside the joint
    limits and, frame to frame, within the servo speed bound."""
    q_cmd = np.clip(q_plan + offsets, rob.lower, rob.upper)
    step = rob.cfg.max_speed_rad_s / fps
    for t in range(1, len(q_cmd)):
        q_cmd[t] = np.clip(q_cmd[t], q_cmd[t - 1] - step, q_cmd[t - 1] + step)
    return q_cmd


def balance_pass(rob: LoadedRobot, tg: Targets, fps: float, res: dict[str, Any], *, keep_going: bool,
                 skip: np.ndarray | None = None, gait_plan: str = "dynamic") -> dict[str, Any]:
    """Balance-aware re-solve of a per-frame result (see the module docstring).  ``gait_plan``
    ("dynamic" or "static") picks the COM plan of a clip with single support."""
    from retarget.api import solve_frames
    from retarget.solver import com_qp

    cfg = rob.cfg
    tg_ref = tg
    if gait.FLAT_FEET:
        tg = flat_feet(rob, tg)
    T = len(res["q"])
    x0 = np.concatenate([res["base_pos"], np.zeros((T, 3)), res["q"]], axis=1)
    kp0, feet0, soles0, com0 = _eval(rob, x0, res["base_quat"])
    zc = float(np.mean(com0[:, 2]))
    foot_anchors = None
    feet_p, soles_p = feet0, soles0
    crouch_dz = np.zeros(T)
    stepping = bool((tg.contact.sum(axis=1) == 1).any())
    if gait.CROUCH_M > 0 and stepping:     # stepping: a crouched walk at constant height
        tg, crouch_dz = gait.crouch(rob, tg, fps=fps)
    tg_steps = tg
    dynamic = stepping and gait_plan == "dynamic"
    plan = tg.contact.copy() if dynamic else support_phases(tg.contact, fps)
    single = plan.sum(axis=1) == 1
    c_ref = com0[:, :2]
    step_shift = np.zeros((T, 2))
    if gait.FOOTSTEPS and stepping:
        tg, foot_anchors, feet_p, soles_p, step_shift = gait.plan_footsteps(rob, tg_steps, kp0, feet0, soles0)
        c_ref = c_ref + step_shift        # shortened steps: the body follows its feet
    foothold_moves = []
    for it in range(FOOTHOLD_ITERATIONS if gait.FOOTSTEPS and stepping else 1):
        A, b = support_halfplanes(rob, feet_p, soles_p, plan, cfg.balance.margin_m)
        if dynamic:     # ZMP preview over the footholds; the COM itself may leave the polygon
            zref = gait.zmp_reference(feet_p, soles_p, plan, fps)
            none = [np.zeros((0, 2))] * T
            c_star, slack = com_qp(c_ref, A, b, zc, fps, acc_weight=DYN_ACC_WEIGHT, A_com=none,
                                   b_com=[np.zeros(0)] * T, zmp_target=zref, zmp_weight=DYN_ZMP_WEIGHT,
                                   ref_weight=DYN_REF_WEIGHT)
        else:           # static: the COM itself inside the single-support polygon, settling over the foot centre
            Ac2, bc2 = support_halfplanes(rob, feet_p, soles_p, plan, SINGLE_MARGIN_M)
            Ac = [Ac2[t] if single[t] else A[t] for t in range(T)]
            bc = [bc2[t] if single[t] else b[t] for t in range(T)]
            centre = np.full((T, 2), np.nan)
            for t in np.flatnonzero(single):
                centre[t] = soles_p[t, 0 if plan[t, 0] else 1, :2]
            w_centre = CENTRE_WEIGHT
            if gait.FOOTSTEPS and stepping:
                centre, w_centre = support_centre_path(centre, single), STEP_CENTRE_WEIGHT
            c_star, slack = com_qp(c_ref, A, b, zc, fps, acc_weight=QP_ACC_WEIGHT, A_com=Ac, b_com=bc,
                                   c_target=centre, target_weight=w_centre)
        if it == 0 and np.abs(c_star - c_ref).max() < 1e-3 and not stepping and \
                (keep_going or not (res["status"] == STATUS_FAILED).any()):
            out = _copy(res)                 # already balanced: keep the per-frame solution (without keep_going
            break                            # only when it has no failed frame: the re-solve below raises there)
        targets = np.concatenate([c_star, np.full((T, 1), COM_WEIGHT)], axis=1)
        tg_solve = gait.shift_body(tg, c_star - c_ref) if SHIFT_BODY and stepping else tg
        if gait.BEND_KNEES and stepping:
            tg_solve = gait.bend_knees(rob, tg_solve)
        out = solve_frames(rob, tg_solve, fps, keep_going=keep_going, skip=skip, com_targets=targets,
                           clearance=swing_clearance(tg.contact), dq_max=balance_speed_bounds(rob, fps, tg.contact),
                           foot_anchors=foot_anchors)
        x1 = np.concatenate([out["base_pos"], np.zeros((T, 3)), out["q"]], axis=1)
        kp1, feet1, soles1, com1 = _eval(rob, x1, out["base_quat"])
        on = tg.contact
        move = float(np.linalg.norm(soles1[:, :, :2] - soles_p[:, :, :2], axis=2)[on].max(initial=0.0))
        foothold_moves.append(round(move * 1000, 1))
        if move < FOOTHOLD_TOL_M:
            break
        # a foot that could not reach its foothold landed elsewhere: plan the COM over where the
        # feet really are and solve again (same foot targets: re-planning the footholds from the
        # landings drifts them away from the human's, 10 cm in three rounds on a turning clip)
        feet_p, soles_p = gait.plan_footsteps(rob, tg_steps, kp1, feet1, soles1, limit=False)[2:4]
    x1 = np.concatenate([out["base_pos"], np.zeros((T, 3)), out["q"]], axis=1)
    kp1, feet1, soles1, com1 = _eval(rob, x1, out["base_quat"])
    com_miss = np.linalg.norm(com1[:, :2] - c_star, axis=1)     # COM plan not achieved by the IK [m]
    sag = None
    if cfg.balance.sag_compensation:
        from retarget.compliance import offset_summary, sag_offsets

        # the load follows the plan: on the stance foot until the COM has moved (support_phases),
        # not from the swing foot's touch-down (measured: the stance leg then sags at every landing,
        # the robot rolls 2 deg onto the new foot's edge)
        load = None
        if dynamic:      # in double support the load follows the planned ZMP, not the COM
            load = cart_table_zmp(c_star, zc, fps)
        off = sag_offsets(rob, out["q"], out["base_pos"], out["base_quat"], plan, load_point=load,
                          fps=fps if dynamic else None)
        out["q_planned"] = out["q"].copy()
        out["feed_forward"] = off
        out["q"] = commanded_targets(rob, out["q_planned"], off, fps)
        sag = offset_summary(off, rob.joint_names, out["q"], fps)
    com_m0, zmp_m0 = support_margins(rob, feet0, soles0, com0, tg.contact, fps)
    com_m1, zmp_m1 = support_margins(rob, feet1, soles1, com1, tg.contact, fps)
    nanmin = lambda a: round(float(np.nanmin(a)) * 1000, 2) if np.isfinite(a).any() else None  # noqa: E731
    req = cfg.balance.margin_m
    out["balance_summary"] = {
        "gait_plan": (gait_plan if stepping else None),     # COM plan of a clip with single support
        "deviation": {   # what balancing changed relative to the plain per-frame IK
            "com_shift_max_mm": round(float(np.abs(com1[:, :2] - com0[:, :2]).max()) * 1000, 2),
            "base_shift_max_mm": round(float(np.abs(out["base_pos"] - res["base_pos"]).max()) * 1000, 2),
            "joint_change_max_rad": round(float(np.abs(out["q"] - res["q"]).max()), 4),
            "keypoint_error_median_mm_before": round(float(np.median(np.linalg.norm(kp0 - tg_ref.pos, axis=2))) * 1000, 2),
            "keypoint_error_median_mm_after": round(float(np.median(np.linalg.norm(kp1 - tg_ref.pos, axis=2))) * 1000, 2),
            "crouch_mm_mean": round(float(-np.mean(crouch_dz)) * 1000, 1),   # pelvis lowered vs the human's (stepping)
            "foothold_moves_mm": foothold_moves,
            "step_shift_max_mm": round(float(np.abs(step_shift).max(initial=0)) * 1000, 1),   # body moved by shorter steps   # per planning iteration: worst stance sole off its foothold
        },
        "support": {"com_margin_min_mm_before": nanmin(com_m0), "com_margin_min_mm_after": nanmin(com_m1),
                    "zmp_margin_min_mm_before": nanmin(zmp_m0), "zmp_margin_min_mm_after": nanmin(zmp_m1),
                    "frames_zmp_below_margin_after": int(np.sum(zmp_m1 < req - 1e-3)),
                    "qp_slack_max_mm": round(float(slack.max(initial=0)) * 1000, 2),
                    "com_plan_miss_max_mm": round(float(com_miss.max(initial=0)) * 1000, 2),
                    "margin_required_mm": req * 1000},
        # streamed targets = planned pose + static sag of the servos (retarget.compliance); the
        # margins above are those of the planned pose
        "sag_compensation": sag,
    }
    return out


def solve_windows(rob: LoadedRobot, tg: Targets, fps: float, res: dict[str, Any], *,
                  keep_going: bool) -> dict[str, Any]:
    """Re-solve ``res`` (from ``api.solve_frames``) in windows; returns an updated copy."""
    from retarget.solver import IKFailed, _quat_mat, quat_from_w, window_solver

    cfg = rob.cfg
    T, n = res["q"].shape
    N = min(cfg.balance.window, T)
    out = _copy(res)
    if T < 3:
        return out
    ws = window_solver(rob, N, float(fps))
    dq = cfg.max_speed_rad_s / fps
    x_pf = np.concatenate([res["base_pos"], np.zeros((T, 3)), res["q"]], axis=1)
    quats = res["base_quat"]
    kp0, feet0, soles0, com0 = _eval(rob, x_pf, quats)
    anchored = np.zeros((T, 2), bool)
    anchored[1:] = tg.contact[1:] & tg.contact[:-1]
    anchors = soles0[:, :, :2].reshape(T, 4)
    zc = float(np.mean(com0[:, 2]))
    lbx = np.tile(np.r_[np.full(6, -np.inf), rob.lower], N)
    ubx = np.tile(np.r_[np.full(6, np.inf), rob.upper], N)
    x_new = x_pf.copy()
    failed, iters = 0, []
    overlap = N // 4 if N < T else 0        # frames re-solved by the next window (ZMP needs c_{t+1})
    stride = N - overlap
    starts = list(range(0, T - N + 1, stride))
    if starts[-1] + N < T:
        starts.append(T - N)
    for s in starts:
        sl = slice(s, s + N)
        before = [max(s - 2, 0), max(s - 1, 0)]
        xb = np.stack([x_new[i] for i in before], axis=1)      # each in its own chart (quats[i])
        pf = np.stack([np.concatenate([_quat_mat(quats[t]).reshape(-1), tg.pos[t].reshape(-1, order="F"),
                                       tg.torso_rot[t].reshape(-1), tg.foot_rot[t].reshape(-1), anchors[t]])
                       for t in range(s, s + N)], axis=1)
        params = [xb, pf, np.array([zc])]
        lbg, ubg = ws.bounds(tg.contact[sl], anchored[sl], dq)
        if s == 0:    # no speed bound against the (fictitious) frames before the clip
            lbg[ws.rows_frame - n:ws.rows_frame] = -np.inf
            ubg[ws.rows_frame - n:ws.rows_frame] = np.inf
        X, ret, it, ok = ws.solve(x_new[sl].reshape(-1), params, lbx, ubx, lbg, ubg)
        iters.append(it)
        if not ok:
            failed += 1
            if not keep_going:
                raise IKFailed(s, f"window: {ret}", {"window_start": s, "window_frames": N, "iterations": it})
            out["status"][sl] = np.maximum(out["status"][sl], STATUS_FAILED)
            continue
        end = s + N if s == starts[-1] else s + stride
        for t in range(s, end):         # overwrite from s: consistent with the fixed frames s-2, s-1
            x_new[t] = X[t - s]
    for t in range(T):
        if np.any(x_new[t] != x_pf[t]):
            out["base_pos"][t] = x_new[t, :3]
            out["base_quat"][t] = quat_from_w(quats[t], x_new[t, 3:6])
            out["q"][t] = x_new[t, 6:]
    x_final = np.concatenate([out["base_pos"], np.zeros((T, 3)), out["q"]], axis=1)
    kp1, feet1, soles1, com1 = _eval(rob, x_final, out["base_quat"])
    err = np.linalg.norm(kp1 - tg.pos, axis=2)
    out["residual"] = np.sqrt(np.mean(err ** 2, axis=1))
    out["window_summary"] = {
        "windows": len(starts), "window_frames": N, "window_failures": failed,
        "window_iterations_mean": round(float(np.mean(iters)), 2) if iters else 0.0,
        "smoothing_deviation": {   # what the windowed re-solve changed relative to its input
            "base_shift_max_mm": round(float(np.abs(out["base_pos"] - res["base_pos"]).max()) * 1000, 2),
            "joint_change_max_rad": round(float(np.abs(out["q"] - res["q"]).max()), 4),
            "keypoint_error_median_mm_before": round(float(np.median(np.linalg.norm(kp0 - tg.pos, axis=2))) * 1000, 2),
            "keypoint_error_median_mm_after": round(float(np.median(err)) * 1000, 2),
        },
    }
    return out
