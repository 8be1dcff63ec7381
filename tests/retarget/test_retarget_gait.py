"""The dynamic gait of the balance mode: ZMP reference, ZMP-preview COM QP (cart-table model),
dynamic retiming, opened double supports, the dynamic servo feed-forward, a corpus walk through
the MuJoCo check at the human's pace, and the pipeline's static fallback."""
from __future__ import annotations

import numpy as np
import pytest

from retarget import gait
from retarget.api import retarget_motion
from retarget.robot_model import load_robot
from retarget.robots import default_robot
from retarget.retime import DYN_DS_MIN_S, DYN_LEAD_DS_MIN_S, DYN_MAX_RETIME, DYN_SS_MIN_S, _runs, time_warp
from retarget.solver import com_qp
from retarget.window import G, SINGLE_MARGIN_M, support_halfplanes, support_margins

FPS = 20.0
ZC = 0.22           # COM height of the default robot, about [m]
MARGIN = 0.02


def _contact(pattern: str) -> np.ndarray:
    """'3' both feet, '1' left only, '2' right only, '0' flight."""
    return np.array([[c in "13", c in "23"] for c in pattern], bool)


def _walk_plan(steps: int = 6, ss: int = 9, ds: int = 3, lead: int = 10, step_m: float = 0.08):
    """Footholds of a straight walk at the human's pace: left foot at y = +0.05, right at -0.05,
    each landing ``step_m`` ahead of the other foot; returns (feet (T, 2, 9), soles (T, 2, 3), contact)."""
    pattern = "3" * lead
    for i in range(steps):
        pattern += ("1" if i % 2 == 0 else "2") * ss + "3" * ds     # left stance first: the right foot swings
    pattern += "3" * lead
    contact = _contact(pattern)
    T = len(contact)
    soles = np.zeros((T, 2, 3))
    soles[:, 0, 1], soles[:, 1, 1] = 0.05, -0.05
    x = [0.0, 0.0]
    for t in range(T):
        for s in range(2):
            if t > 0 and contact[t, s] and not contact[t - 1, s]:      # touch-down: one step ahead
                x[s] = x[1 - s] + step_m
        soles[t, 0, 0], soles[t, 1, 0] = x
    # swing frames: the sole where it will land (the polygons only use stance soles)
    feet = np.tile(np.eye(3).reshape(-1), (T, 2, 1))
    return feet, soles, contact


def _zmp_fd(c: np.ndarray) -> np.ndarray:
    """Cart-table ZMP of a COM path by central differences, the path at rest before and after."""
    cp = np.concatenate([c[:1], c, c[-1:]])
    acc = (cp[2:] - 2 * cp[1:-1] + cp[:-2]) * FPS ** 2
    return c - ZC / G * acc


@pytest.fixture(scope="module")
def rob():
    return load_robot(default_robot())


@pytest.fixture(scope="module")
def preview(rob):
    feet, soles, contact = _walk_plan()
    T = len(contact)
    A, b = support_halfplanes(rob, feet, soles, contact, MARGIN)
    zref = gait.zmp_reference(feet, soles, contact, FPS)
    c_ref = 0.5 * (soles[:, 0, :2] + soles[:, 1, :2])                 # a COM path with no lateral sway
    none = [np.zeros((0, 2))] * T
    c, slack = com_qp(c_ref, A, b, ZC, FPS, acc_weight=1e-4, A_com=none, b_com=[np.zeros(0)] * T,
                      zmp_target=zref, zmp_weight=100.0, ref_weight=0.1)
    return feet, soles, contact, zref, c, slack


def test_zmp_reference_rolls_heel_to_toe_and_moves_across_double_support():
    feet, soles, contact = _walk_plan()
    ref = gait.zmp_reference(feet, soles, contact, FPS, roll_m=0.01)
    assert np.isfinite(ref).all()
    code = contact[:, 0] + 2 * contact[:, 1]
    runs = _runs(code.astype(int))
    for a, e, k in runs:
        if k in (1, 2):
            s = k - 1
            d = ref[a:e] - soles[a:e, s, :2]
            assert np.all(np.abs(d[:, 1]) < 1e-12)                    # on the foot's centre line
            assert np.all(np.diff(d[:, 0]) > 0) and d[0, 0] < 0 < d[-1, 0] and np.abs(d[:, 0]).max() < 0.01
    for i, (a, e, k) in enumerate(runs[1:-1], 1):                     # a double support between two steps
        if k == 3:
            y = ref[a - 1:e + 1, 1]
            assert np.all(np.diff(y) * np.sign(y[-1] - y[0]) > 0)     # monotone from one foot to the other
    assert np.allclose(ref[0], 0.5 * (soles[0, 0, :2] + soles[0, 1, :2]))   # starts between the feet


def test_preview_qp_keeps_the_cart_table_zmp_inside_the_stance_foot(rob, preview):
    feet, soles, contact, zref, c, slack = preview
    assert slack.max() < 1e-6
    com = np.c_[c, np.full(len(c), ZC)]
    com_m, zmp_m = support_margins(rob, feet, soles, com, contact, FPS)
    # the ZMP (c - zc/g c'') stays inside the support polygon with the margin ...
    assert np.nanmin(zmp_m[1:-1]) > MARGIN - 1e-4
    # ... and near its reference (heel -> toe in the stance foot), while the COM is not carried over
    # the stance foot centre as in the static plan (COM margin >= SINGLE_MARGIN_M there): it sways
    # less than the feet are apart
    single = contact.sum(axis=1) == 1
    assert np.sqrt(np.mean(np.sum((_zmp_fd(c) - zref)[single] ** 2, axis=1))) < 0.01
    assert np.nanmin(com_m[single]) < SINGLE_MARGIN_M - 0.01
    assert 0.01 < np.ptp(c[:, 1]) < 0.1


def test_preview_qp_zmp_matches_finite_differences_of_the_planned_com(rob, preview):
    """The QP's three-tap ZMP rows against an independent second-difference scheme (np.gradient
    twice, a wider stencil), on interior frames."""
    feet, soles, contact, zref, c, slack = preview
    acc = np.gradient(np.gradient(c, 1 / FPS, axis=0), 1 / FPS, axis=0)   # a 5-point stencil
    zmp_wide = c - ZC / G * acc
    inner = slice(3, len(c) - 3)
    # two discretisations of the same smooth path agree to a few mm, so the margin is no artefact
    # of the three-tap stencil
    assert np.abs(zmp_wide[inner] - _zmp_fd(c)[inner]).max() < 0.01
    com = np.c_[c, np.full(len(c), ZC)]
    _, zmp_m = support_margins(rob, feet, soles, com, contact, FPS)
    assert np.allclose(c - ZC / G * _acc3(c), _zmp_fd(c))
    assert np.nanmin(zmp_m[inner]) > MARGIN - 1e-4


def _acc3(c: np.ndarray) -> np.ndarray:
    cp = np.concatenate([c[:1], c, c[-1:]])
    return (cp[2:] - 2 * cp[1:-1] + cp[:-2]) * FPS ** 2


def test_preview_qp_zmp_term_alone_inverts_the_cart_table():
    """With no active constraint and no pull to the COM reference, the QP returns the COM path
    whose ZMP is the target exactly (the ZMP tracking term's Hessian and gradient are consistent)."""
    T = 40
    rng = np.random.default_rng(0)
    c_true = np.cumsum(rng.normal(0, 0.002, (T, 2)), axis=0)
    c_true[:2], c_true[-2:] = c_true[2], c_true[-3]                   # at rest at both ends
    target = _zmp_fd(c_true)
    box = [np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]])] * T          # +-1 m: never active
    c, _ = com_qp(np.zeros((T, 2)), box, [np.ones(4)] * T, ZC, FPS, acc_weight=0.0,
                  zmp_target=target, zmp_weight=1.0, ref_weight=1e-9)
    assert np.abs(c - c_true).max() < 1e-4


def test_dynamic_time_warp_keeps_the_human_pace():
    # a generated walk: 1-frame double supports, one foot straight onto the other, a 4-frame swing
    c = _contact("333" + "1" * 9 + "3" + "2" * 9 + "1" * 9 + "3" + "2" * 4 + "3" * 20)
    tt = time_warp(c, FPS, dynamic=True)
    factor = (len(tt) - 1) / (len(c) - 1)
    assert 1.0 < factor <= DYN_MAX_RETIME
    assert tt[0] == 0 and np.isclose(tt[-1], len(c) - 1) and np.all(np.diff(tt) > 0)
    static = time_warp(c, FPS)
    assert (len(static) - 1) / (len(c) - 1) > 2 * factor                # the static plan is far slower
    # durations in output frames: the first double support, the 4-frame swing, a 1-frame double support
    t_of = lambda i: float(np.interp(i, tt, np.arange(len(tt))))           # noqa: E731
    assert t_of(3) - t_of(0) >= DYN_LEAD_DS_MIN_S * FPS - 1.5
    a = 3 + 9 + 1 + 9 + 9 + 1
    assert t_of(a + 4) - t_of(a - 1) >= DYN_SS_MIN_S * FPS - 1.0
    assert t_of(3 + 9 + 1) - t_of(3 + 9 - 1) >= DYN_DS_MIN_S * FPS - 1.0
    assert np.array_equal(time_warp(_contact("3" * 30), FPS, dynamic=True), np.arange(30.0))


def test_open_double_support_inserts_both_feet_down_between_two_single_supports():
    c = _contact("3" * 3 + "1" * 8 + "2" * 8 + "3" * 3)
    out = gait.open_double_support(c, FPS, ds_s=0.2)
    code = out[:, 0] + 2 * out[:, 1]
    assert np.array_equal(code[9:13], [3, 3, 3, 3])                     # 2 frames each side of the switch
    assert (code[3:9] == 1).all() and (code[13:19] == 2).all()
    assert np.array_equal(gait.open_double_support(c[:3], FPS), c[:3])
    assert (out | ~c).all()                                             # only adds contact


def test_open_double_support_widens_a_one_frame_double_support():
    """The one-frame double support that ``ground_flight`` makes of a one-frame flight on the
    resampled clip is widened to ``ds_s`` like a direct switch; a double support between two
    stances of the same foot (a tap) is left as it is."""
    c = _contact("1" * 8 + "3" + "2" * 8)
    code = (lambda o: o[:, 0] + 2 * o[:, 1])(gait.open_double_support(c, FPS, ds_s=0.2))
    assert np.array_equal(np.flatnonzero(code == 3), [6, 7, 8, 9])    # 4 frames = 0.2 s at 20 fps
    assert (code[:6] == 1).all() and (code[10:] == 2).all()
    tap = _contact("1" * 8 + "3" + "1" * 8)
    assert np.array_equal(gait.open_double_support(tap, FPS, ds_s=0.2), tap)


def test_dynamic_feed_forward_adds_the_damping_of_a_moving_joint(rob):
    """``sag_offsets(fps=...)``: on a pose held still it is the static sag; moving one joint at
    constant speed adds ``damping * speed / kp`` to its target (the servo model lags by that)."""
    from retarget.compliance import sag_offsets

    m = rob.model
    T = 12
    q = np.zeros((T, rob.n))
    base = np.tile(np.asarray(m.qpos0[:3]), (T, 1))
    quat = np.tile([1.0, 0, 0, 0], (T, 1))
    contact = np.ones((T, 2), bool)
    still_dyn = sag_offsets(rob, q, base, quat, contact, fps=FPS)
    still = sag_offsets(rob, q, base, quat, contact, max_offset_rad=0.2)
    assert np.allclose(still_dyn[3:-3], still[3:-3], atol=1e-6)
    j = rob.joint_names.index("l_sho_pitch")                            # an arm joint: no load change
    speed = 1.0
    q[:, j] = speed * np.arange(T) / FPS
    moving = sag_offsets(rob, q, base, quat, contact, fps=FPS)
    jid = m.joint("l_sho_pitch").id
    damping = float(m.dof_damping[m.jnt_dofadr[jid]])
    kp = next(float(m.actuator_gainprm[a, 0]) for a in range(m.nu) if m.actuator_trnid[a, 0] == jid)
    assert damping > 0
    gain = moving[4:-4, j] - still[4:-4, j]                             # gravity changes with the arm angle:
    gravity = sag_offsets(rob, q, base, quat, contact, max_offset_rad=0.2)[4:-4, j] - still[4:-4, j]
    assert np.allclose(gain - gravity, damping * speed / kp, atol=2e-3)


def test_walking_clip_passes_the_check_at_the_human_pace():
    """A corpus walk (base 5) retargeted with the default balance mode: dynamic gait, retime <= 1.5,
    passes the MuJoCo check."""
    from parco.corpus.build import CorpusConfig, make_base
    from sim.api import check_trajectory

    clip = make_base(CorpusConfig(), 5, with_mirror=False)[0]
    spec = default_robot()
    traj, s = retarget_motion(np.asarray(clip.rendered.joints, float), spec, balance=True, keep_going=True,
                              fps=FPS, quality=False)
    assert s["gait_plan"] == "dynamic" and 1.0 <= s["retime_factor"] <= 1.5
    assert s["support"]["qp_slack_max_mm"] < 1.0
    rep = check_trajectory(traj, spec)
    assert rep.passed, rep.reason


def test_standing_clip_has_no_gait_plan():
    from retarget.synthetic import synthetic_clip

    _, s = retarget_motion(synthetic_clip("wave", 1.0), balance=True, quality=False)
    assert s["gait_plan"] is None and s["retime_factor"] == 1.0


def test_run_replans_with_the_static_gait_when_the_dynamic_plan_fails(tmp_path, monkeypatch):
    """``parco run``'s check stage: a failing dynamic plan is re-planned once with the static gait;
    the report and the summary say which plan ran and why."""
    import json

    from parco import pipeline
    from parco.motion import HumanMotion
    from retarget.synthetic import synthetic_clip

    walk = HumanMotion(joints=synthetic_clip("walk", 2.0, seed=3), fps=FPS, text="walk")
    monkeypatch.setattr(pipeline, "generate", lambda *a, **k: walk)
    real_check = pipeline.check
    seen = []

    def check(traj, robot="default", *, settings=None):
        rep = real_check(traj, robot, settings=settings)
        seen.append(traj.n_frames)
        if len(seen) == 1:       # the dynamic plan "falls"
            import dataclasses

            return dataclasses.replace(rep, passed=False, reason="cop_on_edge at t=1.00 s: forced by the test")
        return rep

    monkeypatch.setattr(pipeline, "check", check)
    lines = []
    res = pipeline.run("walk", out_dir=tmp_path / "run", port=None, clean_feet=False, candidates=1,
                       echo=lines.append, force=False)
    names = [s.name for s in res.stages]
    assert names == ["generate", "retarget", "check", "retarget", "check"]
    assert len(seen) == 2 and seen[1] > seen[0]                         # the static plan is slower
    text = "\n".join(lines)
    assert "dynamic gait" in text and "static gait (fallback)" in text and "re-planning" in text
    extra = json.loads((tmp_path / "run" / "report.json").read_text())["extra"]["retarget"]
    assert extra["gait_plan"] == "static" and extra["fallback_from"]["gait"] == "dynamic"
    assert "forced by the test" in extra["fallback_from"]["reason"]
    assert extra["retime_factor"] > extra["fallback_from"]["retime_factor"]


def test_needs_static_fallback_only_for_a_failed_dynamic_plan():
    from types import SimpleNamespace

    from parco.pipeline import needs_static_fallback

    fail, ok = SimpleNamespace(passed=False), SimpleNamespace(passed=True)
    assert needs_static_fallback({"gait_plan": "dynamic"}, fail)
    assert not needs_static_fallback({"gait_plan": "dynamic"}, ok)
    assert not needs_static_fallback({"gait_plan": "static"}, fail)
    assert not needs_static_fallback({"gait_plan": None}, fail)
    assert not needs_static_fallback({}, fail)


def test_low_foot_support_stands_a_sliding_foot_but_not_a_jump():
    from retarget.retime import low_foot_support

    c = _contact("3" * 5 + "0" * 8 + "3" * 5)
    h = np.zeros((len(c), 2))
    h[5:13] = [0.02, 0.12]                     # left toe low (sliding), right foot swinging
    out = low_foot_support(c, h, 0.05, FPS)
    assert out[5:13, 0].all() and not out[:, 1].any() and not out[:5].any() and not out[13:].any()
    h[5:13] = [0.02, 0.12]
    h[8] = [0.08, 0.15]                        # one frame with both feet high: a hop, left alone
    assert not low_foot_support(c, h, 0.05, FPS).any()
    short = _contact("3" * 5 + "0" * 3 + "3" * 5)   # a 0.15 s gap: ground_flight's (both feet)
    assert not low_foot_support(short, np.zeros((len(short), 2)), 0.05, FPS).any()


def test_unknown_gait_is_a_one_line_error():
    from retarget.errors import RetargetError
    from retarget.synthetic import synthetic_clip

    with pytest.raises(RetargetError, match="gait 'fast' is unknown; expected one of dynamic, static"):
        retarget_motion(synthetic_clip("walk", 1.0), balance=True, gait="fast")


def test_settle_end_puts_the_swing_foot_down_and_holds_the_last_pose():
    from parco.skeleton import SMPL22
    from retarget.synthetic import synthetic_clip

    j = synthetic_clip("walk", 2.0)
    c = _contact("2" * 10 + "1" * 30)                  # ends on the left foot, the right one swinging
    la, lt = SMPL22.feet_left
    ra, rt = SMPL22.feet_right
    j[-1, [ra, rt], 1] = j[-1, [la, lt], 1] + 0.08     # the right foot 8 cm up in the last frame
    out, n = gait.settle_end(j, c, FPS)
    assert n == round((gait.SETTLE_LAND_S + gait.SETTLE_HOLD_S) * FPS) and len(out) == len(j) + n
    assert np.array_equal(out[:len(j)], j)
    end = out[-1]
    assert np.allclose(end[[ra, rt], 1], end[[la, lt], 1])              # both feet on the same level
    assert np.allclose(end[[ra, rt]][:, [0, 2]], j[-1, [ra, rt]][:, [0, 2]])   # where it was, horizontally
    others = [k for k in range(22) if k not in (ra, rt, SMPL22.index("R_knee"))]
    assert np.allclose(out[len(j):, others], j[-1, others])           # the rest of the pose held
    drop = np.diff(out[len(j) - 1:, rt, 1])
    assert (drop <= 1e-12).all() and np.allclose(out[-round(gait.SETTLE_HOLD_S * FPS):, rt, 1], end[rt, 1])
    for ends in ("3", "0"):                                          # both feet down / flight: unchanged
        same, k = gait.settle_end(j, _contact("2" * 10 + "1" * 29 + ends), FPS)
        assert k == 0 and same is j
    assert gait.settle_end(j, _contact("3" * 10 + "1" * 30), FPS)[1] == 0   # no steps (a one-leg stand)


def test_walk_cut_mid_step_ends_at_rest_on_both_feet(rob):
    """A walk cut with one foot in the air: the dynamic plan puts it down and ends at rest, both
    feet on the floor, COM still and the cart-table ZMP inside the support by the margin, and it
    passes the MuJoCo check."""
    from retarget.synthetic import synthetic_clip
    from retarget.window import _eval, cart_table_zmp

    clip = synthetic_clip("walk", 2.0, seed=3)
    traj, s = retarget_motion(clip, default_robot(), balance=True, keep_going=True, fps=FPS, quality=False)
    assert s["gait_plan"] == "dynamic" and s["settle_frames_added"] > 0
    x = np.concatenate([traj.base_pos, np.zeros((traj.n_frames, 3)), traj.q_planned], axis=1)
    _, feet, soles, com = _eval(rob, x, traj.base_quat)
    k = round(gait.SETTLE_HOLD_S * FPS)                              # the final stand
    assert (soles[-k:, :, 2] < 0.003).all()                          # both soles on the floor
    speed = np.linalg.norm(np.diff(com[-k:, :2], axis=0), axis=1) * FPS
    assert speed[-3:].max() < 0.005 and (np.diff(speed) <= 1e-4).all()   # the COM slows down to rest [m/s]
    both = np.ones((len(com), 2), bool)
    _, zmp_m = support_margins(rob, feet, soles, com, both, FPS)
    assert zmp_m[-k:].min() >= MARGIN - 2e-3
    centre = 0.5 * (soles[-1, 0, :2] + soles[-1, 1, :2])
    assert np.linalg.norm(cart_table_zmp(com[:, :2], ZC, FPS)[-1] - centre) < 0.01   # over the middle of the feet
    from sim.api import check_trajectory

    rep = check_trajectory(traj, default_robot())       # without the settle: cop_on_edge 0.1 s before the end
    assert rep.passed, rep.reason


def test_hop_support_stands_a_walks_hop_on_the_lower_foot_but_not_a_jump():
    from retarget.retime import hop_support

    walk = _contact("3" * 4 + "1" * 8 + "2" * 8 + "0" * 6 + "3" * 6)   # a 0.3 s hop after two steps
    h = np.full((len(walk), 2), 0.15)
    h[20:26] = [0.09, 0.18]                    # both toes high; the left one lower
    out = hop_support(walk, h, FPS)
    assert out[20:26, 0].all() and out.sum() == 6
    jump = _contact("3" * 10 + "0" * 6 + "3" * 10)                  # no steps: a jump keeps its flight
    assert not hop_support(jump, h[:len(jump)], FPS).any()
    long = _contact("3" * 4 + "1" * 8 + "2" * 8 + "0" * 10 + "3" * 6)   # 0.5 s: a real jump
    assert not hop_support(long, np.zeros((len(long), 2)), FPS).any()
    short = _contact("3" * 4 + "1" * 8 + "2" * 8 + "0" * 3 + "3" * 6)   # 0.15 s: ground_flight's
    assert not hop_support(short, np.zeros((len(short), 2)), FPS).any()


def test_tap_support_keeps_a_foot_down_that_lands_where_it_lifted():
    from retarget.retime import tap_support

    c = _contact("3" * 10 + "1" * 4 + "3" * 10 + "1" * 8 + "3" * 10)   # right foot: a 0.2 s tap, a 0.4 s swing
    xy = np.zeros((len(c), 2, 2))
    xy[:, 1] = [0.0, -0.05]
    xy[24:, 1, 0] += 0.01                      # the tap lands 1 cm on
    out = tap_support(c, xy, FPS)
    assert out[10:14, 1].all() and out.sum() == 4                   # the 0.4 s swing is a step
    xy[14:, 1, 0] += 0.05                      # the tap lands 6 cm on: a (short) step
    assert not tap_support(c, xy, FPS).any()


def test_balance_warm_start_flags_frames_and_the_re_solve_still_raises(monkeypatch):
    """The per-frame pass at human pace is only the balance pass's starting point: it flags an
    unreachable frame (keep_going) instead of stopping the run; the balance re-solve of every frame
    keeps the caller's ``keep_going`` (False: its failures raise)."""
    import retarget.api as api
    from retarget.solver import IKFailed
    from retarget.synthetic import synthetic_clip
    from retarget.trajectory import STATUS_FAILED

    real = api.solve_frames
    calls = []

    def solve(*a, keep_going, **k):
        calls.append(keep_going)
        return real(*a, keep_going=keep_going, **k)

    monkeypatch.setattr(api, "solve_frames", solve)
    _, s = retarget_motion(synthetic_clip("walk", 2.0, seed=3), default_robot(), balance=True, quality=False)
    assert s["retime_factor"] > 1.0 and calls[0] is True and set(calls[1:]) == {False}

    def failing(*a, keep_going, **k):
        if not keep_going:
            raise IKFailed(3, "unreachable", {"residual_m": 0.2, "max_residual_m": 0.1})
        return real(*a, keep_going=keep_going, **k)

    monkeypatch.setattr(api, "solve_frames", failing)
    with pytest.raises(IKFailed, match="unreachable"):
        retarget_motion(synthetic_clip("walk", 2.0, seed=3), default_robot(), balance=True, quality=False)

    # a standing clip slowed on request is balanced without re-planning: a frame the warm start flagged must
    # still be re-solved (and raise) when the caller did not ask for keep_going
    def flagging(*a, keep_going, **k):
        if not keep_going:
            raise IKFailed(3, "unreachable", {"residual_m": 0.2, "max_residual_m": 0.1})
        out = real(*a, keep_going=keep_going, **k)
        out["status"][3] = STATUS_FAILED
        return out

    monkeypatch.setattr(api, "solve_frames", flagging)
    stand = synthetic_clip("stand", 2.0, seed=3)
    with pytest.raises(IKFailed, match="unreachable"):
        retarget_motion(stand, default_robot(), balance=True, quality=False, retime=1.5)
    traj, _ = retarget_motion(stand, default_robot(), balance=True, quality=False, retime=1.5, keep_going=True)
    assert (traj.status == STATUS_FAILED).any()
