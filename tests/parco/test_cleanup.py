"""Foot-contact cleanup (parco.cleanup): a synthetic skating walk is planted back onto its golden
footprints; bone lengths, the root, the upper body and far swing frames are untouched."""
import numpy as np
import pytest

from parco.cleanup import CleanupConfig, CleanupError, clean_foot_contacts, foot_measures, stance_mask, two_bone_ik
from parco.errors import BridgeError
from parco.feature_layout import layout
from parco.motion import HumanMotion
from parco.skeleton import SMPL22

FPS = 20.0
T, PERIOD, STANCE = 60, 24, 14          # 3 s, 1.2 s gait cycle, 60 % stance per foot
SPEED = 0.03                             # pelvis forward [m/frame] (0.6 m/s)
PELVIS_Y = 0.75
LEG_IDX = {side: tuple(SMPL22.index(p + n) for n in ("hip", "knee", "ankle", "foot"))
           for side, p in (("left", "L_"), ("right", "R_"))}


def _rest() -> np.ndarray:
    off = SMPL22.rest_offsets()
    j = np.zeros_like(off)
    for k in range(1, SMPL22.n_joints):
        j[k] = j[SMPL22.parents[k]] + off[k]
    return j


def _stance_truth() -> np.ndarray:
    t = np.arange(T)
    left = ((t + 4) % PERIOD) < STANCE               # phases chosen so that no stance is cut to < 3 frames
    right = ((t + 4 + PERIOD // 2) % PERIOD) < STANCE
    return np.stack([left, right], 1)


def _walk(drift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, 22, 3) walk facing +z (y up) whose stance ankles slide ``drift`` m/frame forward about
    their footprint (``drift=0``: the golden, planted walk), and the true stance mask."""
    rest = _rest()
    truth = _stance_truth()
    root = np.stack([np.zeros(T), np.full(T, PELVIS_Y), SPEED * np.arange(T)], 1)
    j = rest[None] + root[:, None] - rest[0]
    j[:, SMPL22.index("R_wrist"), 1] += 0.1 * np.sin(np.arange(T) / 3)      # something above the legs moves
    fwd = np.tile([0.0, 0.0, 1.0], (T, 1))
    for s, side in enumerate(("left", "right")):
        hip, knee, ankle, toe = LEG_IDX[side]
        edges = np.flatnonzero(np.diff(np.r_[0, truth[:, s].astype(int), 0]))
        runs = list(zip(edges[::2].tolist(), edges[1::2].tolist()))
        swing, stride = PERIOD - STANCE, SPEED * PERIOD
        az, ay = np.zeros(T), np.zeros(T)
        prints = []                                  # (start, stop, ankle z at start, at stop - 1)
        for a, b in runs:
            mid = root[(a + b - 1) // 2, 2]
            az[a:b] = mid + drift * (np.arange(a, b) - (a + b - 1) / 2)
            prints.append((a, b, az[a], az[b - 1]))
        a0, b0, s0, e0 = prints[0]
        a1, b1, s1, e1 = prints[-1]
        prints = [(a0 - PERIOD, b0 - PERIOD, s0 - stride, e0 - stride)] + prints + \
                 [(a1 + PERIOD, b1 + PERIOD, s1 + stride, e1 + stride)]
        for t in np.flatnonzero(~truth[:, s]):      # swing: between footprints along a raised arc
            prev = max((p for p in prints if p[1] <= t), key=lambda p: p[1])
            nxt = min((p for p in prints if p[0] > t), key=lambda p: p[0])
            u = (t - (prev[1] - 1)) / (nxt[0] - (prev[1] - 1))
            az[t] = prev[3] + u * (nxt[2] - prev[3])
            ay[t] = 0.08 * np.sin(np.pi * u)
        assert swing > 0
        target = np.stack([j[:, hip, 0], ay, az], 1)
        l1 = np.full(T, np.linalg.norm(rest[knee] - rest[hip]))
        l2 = np.full(T, np.linalg.norm(rest[ankle] - rest[knee]))
        guess = j[:, hip] + np.array([0.0, -0.4, 0.1])
        k_new, a_new, clamped = two_bone_ik(j[:, hip], guess, target, l1, l2, fwd)
        assert not clamped.any()
        j[:, knee], j[:, ankle] = k_new, a_new
        j[:, toe] = a_new + rest[toe] - rest[ankle]
    return j, truth


def _motion(joints: np.ndarray, truth: np.ndarray | None) -> HumanMotion:
    feats = None
    if truth is not None:
        lay = layout("humanml3d")
        feats = np.zeros((T, lay.dim), np.float32)
        feats[:, lay.contacts_left] = truth[:, :1]
        feats[:, lay.contacts_right] = truth[:, 1:]
    return HumanMotion(joints=joints, fps=FPS, features=feats, text="a person walks forward", source="test")


def _interior_stance_speed(joints: np.ndarray, stance: np.ndarray) -> np.ndarray:
    out = []
    for s, (ankle, _toe) in enumerate((SMPL22.feet_left, SMPL22.feet_right)):
        d = np.linalg.norm(np.diff(joints[:, ankle][:, [0, 2]], axis=0), axis=1) * FPS
        out.append(d[stance[1:, s] & stance[:-1, s]])
    return np.concatenate(out)


def test_two_bone_ik_keeps_lengths_and_bend_side():
    rng = np.random.default_rng(0)
    n = 50
    hip = rng.normal(size=(n, 3))
    l1, l2 = rng.uniform(0.3, 0.5, n), rng.uniform(0.3, 0.5, n)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    target = hip + d * rng.uniform(0.2, 1.2, n)[:, None] * (l1 + l2)[:, None]
    old_knee = hip + rng.normal(size=(n, 3))
    knee, ankle, clamped = two_bone_ik(hip, old_knee, target, l1, l2, np.tile([0.0, 0.0, 1.0], (n, 1)))
    np.testing.assert_allclose(np.linalg.norm(knee - hip, axis=1), l1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ankle - knee, axis=1), l2, atol=1e-12)
    reach = np.linalg.norm(target - hip, axis=1) <= (l1 + l2) * 0.9999
    assert (clamped == ~reach).all() and reach.any() and (~reach).any()
    np.testing.assert_allclose(ankle[reach], target[reach], atol=1e-12)
    # the knee stays on the side of the hip -> ankle line where it was
    u = (ankle - hip) / np.linalg.norm(ankle - hip, axis=1, keepdims=True)
    side_old = old_knee - hip - ((old_knee - hip) * u).sum(1, keepdims=True) * u
    assert ((side_old * (knee - hip)).sum(1) > 0).all()


def test_stance_from_channels_and_from_foot_speed():
    joints, truth = _walk(drift=0.01)
    mask, evidence = stance_mask(joints, FPS, _motion(joints, truth).features)
    assert evidence == "contact channels"
    np.testing.assert_array_equal(mask, truth)
    mask, evidence = stance_mask(joints, FPS, None)
    assert evidence == "foot speed"
    assert (mask == truth).mean() > 0.9


def test_skating_walk_is_planted_on_its_golden_footprints():
    golden, truth = _walk(drift=0.0)
    skating, _ = _walk(drift=0.02)                 # 0.4 m/s: above the retargeter's 0.35 m/s contact speed
    before = _interior_stance_speed(skating, truth)
    assert before.min() > 0.35
    cleaned, rep = clean_foot_contacts(_motion(skating, truth))
    assert rep.evidence == "contact channels" and rep.stance_frames == tuple(truth.sum(0))
    assert rep.clamped_frames == 0 and rep.skate_before_m_s > 0.35
    after = _interior_stance_speed(cleaned.joints, truth)
    assert after.max() < 1e-9 and rep.skate_after_m_s < 0.01
    for side in ("left", "right"):
        s = 0 if side == "left" else 1
        _hip, knee, ankle, toe = LEG_IDX[side]
        np.testing.assert_allclose(cleaned.joints[truth[:, s]][:, [ankle, toe]], golden[truth[:, s]][:, [ankle, toe]],
                                   atol=1e-6)
        assert np.abs(cleaned.joints[truth[:, s], knee] - golden[truth[:, s], knee]).max() < 0.01
    assert "foot-contact cleanup" in cleaned.source and cleaned.text == "a person walks forward"


def test_bone_lengths_root_upper_body_and_far_swing_frames_untouched():
    skating, truth = _walk(drift=0.02)
    motion = _motion(skating, truth)
    cfg = CleanupConfig()
    cleaned, rep = clean_foot_contacts(motion, cfg)
    np.testing.assert_allclose(SMPL22.bone_lengths(cleaned.joints), SMPL22.bone_lengths(skating), atol=1e-12)
    legs = {j for side in LEG_IDX.values() for j in side[1:]}
    others = [j for j in range(SMPL22.n_joints) if j not in legs]
    np.testing.assert_array_equal(cleaned.joints[:, others], skating[:, others])
    np.testing.assert_array_equal(cleaned.features, motion.features)
    for s, side in enumerate(("left", "right")):
        near = np.zeros(T, bool)
        for t in np.flatnonzero(truth[:, s]):
            near[max(t - cfg.blend_frames, 0): t + cfg.blend_frames + 1] = True
        far = ~near
        assert far.sum() >= 4
        leg = list(LEG_IDX[side][1:])
        np.testing.assert_array_equal(cleaned.joints[far][:, leg], skating[far][:, leg])
        assert not np.array_equal(cleaned.joints[near][:, leg], skating[near][:, leg])
    assert 0 < rep.frames_changed <= T


def test_retargeter_contact_rule_sees_the_planted_feet():
    """One contact rule end to end: after cleanup, retarget.scaling.detect_contacts (the
    retargeter's rule, default robot thresholds) finds contact on every planted frame."""
    from parco import pipeline
    from retarget.config import load_config
    from retarget.robots import default_robot
    from retarget.scaling import detect_contacts, to_mujoco

    skating, truth = _walk(drift=0.02)
    rcfg = load_config(default_robot().config_path)
    cfg = pipeline.cleanup_config("default")
    assert (cfg.height_m, cfg.speed_m_s) == (rcfg.foot.contact_height_m, rcfg.foot.contact_speed_m_s)
    raw = detect_contacts(to_mujoco(skating), FPS, rcfg)
    assert (raw & truth).sum() < 0.5 * truth.sum()            # skating: the retargeter loses most stance frames
    cleaned, _ = pipeline.cleanup(_motion(skating, truth))
    seen = detect_contacts(to_mujoco(cleaned.joints), FPS, rcfg)
    # the retargeter's speed is the larger neighbouring difference, so a stance's first and last
    # frame (touch-down, lift-off) may read as moving; every frame in between is in contact
    interior = truth & np.r_[truth[:1], truth[:-1]] & np.r_[truth[1:], truth[-1:]]
    assert seen[interior].all()
    assert not seen[~truth].any()
    h, v = foot_measures(cleaned.joints, FPS)
    assert (v[interior] < 1e-9).all() and (h[truth] < rcfg.foot.contact_height_m).all()


def test_cleanup_is_stable_when_applied_twice():
    skating, truth = _walk(drift=0.02)
    once, _ = clean_foot_contacts(_motion(skating, truth))
    twice, rep = clean_foot_contacts(once)
    assert np.abs(twice.joints - once.joints).max() < 1e-6 and rep.max_correction_m < 1e-6


def test_non_smpl_motion_is_refused_with_a_bridge_error():
    kit = HumanMotion(joints=np.zeros((5, 21, 3)), fps=12.5, skeleton="mmm21")
    with pytest.raises(CleanupError, match="SMPL-22") as exc:
        clean_foot_contacts(kit)
    assert isinstance(exc.value, BridgeError)


def test_jittering_foot_length_does_not_slide_the_planted_toe():
    """Decoded model output has no fixed bones: the stance foot keeps its mean length so the toe stays."""
    skating, truth = _walk(drift=0.02)
    rng = np.random.default_rng(1)
    for _hip, _knee, ankle, toe in LEG_IDX.values():
        skating[:, toe] = skating[:, ankle] + (skating[:, toe] - skating[:, ankle]) * rng.uniform(0.9, 1.1, (T, 1))
    cleaned, rep = clean_foot_contacts(_motion(skating, truth))
    lengths0, lengths1 = SMPL22.bone_lengths(skating), SMPL22.bone_lengths(cleaned.joints)
    for s, (hip, knee, ankle, toe) in enumerate(LEG_IDX.values()):
        np.testing.assert_allclose(lengths1[:, [knee, ankle]], lengths0[:, [knee, ankle]], atol=1e-12)
        st = truth[:, s]
        np.testing.assert_allclose(lengths1[~st, toe], lengths0[~st, toe], atol=1e-12)
        edges = np.flatnonzero(np.diff(np.r_[0, st.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            np.testing.assert_allclose(lengths1[a:b, toe], lengths0[a:b, toe].mean(), atol=1e-12)
            np.testing.assert_allclose(cleaned.joints[a:b, toe], cleaned.joints[a, toe][None].repeat(b - a, 0),
                                       atol=1e-9)
    assert rep.skate_after_m_s < 1e-6


def test_support_distance_is_the_pelvis_distance_from_the_planted_feet():
    from parco.cleanup import support_distance

    j = np.zeros((3, SMPL22.n_joints, 3))
    la, ra, pelvis = SMPL22.feet_left[0], SMPL22.feet_right[0], SMPL22.index("pelvis")
    j[:, la] = [0.1, 0.08, 0.0]
    j[:, ra] = [-0.1, 0.08, 0.0]
    j[:, pelvis] = [0.0, 0.9, 0.3]                       # 0.3 m ahead of both ankles
    stance = np.array([[True, True], [True, False], [False, False]])
    expect = np.mean([0.3, np.hypot(0.1, 0.3), np.hypot(0.1, 0.3)])
    assert support_distance(j, stance) == pytest.approx(expect)


def test_motion_clean_cli_is_the_run_stage_on_its_own(tmp_path, capsys):
    import json

    from parco.cli import main as cli
    from parco.pipeline import cleanup

    joints, truth = _walk(drift=0.02)
    src, out, js = tmp_path / "raw.npz", tmp_path / "clean.npz", tmp_path / "cleanup.json"
    _motion(joints, truth).save(src)
    assert cli(["motion", "clean", str(src), "-o", str(out), "--json", str(js)]) == 0
    assert "feet planted" in capsys.readouterr().out
    expected, report = cleanup(HumanMotion.load(src))
    assert np.allclose(HumanMotion.load(out).joints, expected.joints, atol=1e-6)   # float32 on disk
    assert json.loads(js.read_text()) == json.loads(json.dumps(report.to_dict()))
    kit, bad = tmp_path / "kit.npz", tmp_path / "bad.npz"
    HumanMotion(joints=np.zeros((5, 21, 3)), fps=12.5, skeleton="mmm21").save(kit)
    assert cli(["motion", "clean", str(kit), "-o", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "SMPL-22" in err and not bad.exists()
