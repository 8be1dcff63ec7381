"""retarget_motion end to end: acceptance numbers on synthetic clips and the real HumanML3D clip."""
from __future__ import annotations

import numpy as np
import pytest

from parco.motion import HumanMotion
from retarget.api import MotionInputError, retarget_motion
from retarget.robots import default_robot
from retarget.synthetic import synthetic_clip
from retarget.trajectory import STATUS_INPUT_NAN, JointTrajectory


def _accept(summary):
    q = summary["quality"]
    assert q["joint_limit_violations"] == 0
    assert q["speed_violations"] == 0
    assert q["skate_mm_per_frame"]["median"] < 5.0
    assert q["penetration_max_mm"] <= 5.0
    assert q["failed_frames"] == 0
    assert q["verdict"].startswith("PASS")


@pytest.mark.parametrize("kind", ["walk", "squat", "wave"])
def test_synthetic_clips_meet_acceptance(kind, tmp_path):
    motion = HumanMotion(synthetic_clip(kind, 3.0, seed=1), fps=20.0, text=kind)
    traj, summary = retarget_motion(motion, default_robot())
    _accept(summary)
    assert traj.robot == "parco_op3" and traj.text == kind
    assert traj.model_hash == default_robot().model_hash()
    assert traj.reference.shape == (60, len(traj.reference_names), 3)
    assert summary["quality"]["keypoint_error_mm"]["median"] < 20.0
    traj.save(tmp_path / "t.npz")
    assert JointTrajectory.load(tmp_path / "t.npz").content_hash() == traj.content_hash()


@pytest.mark.needs_data
def test_shared_real_clip(shared_sample):
    joints = np.load(shared_sample / "new_joints" / "012314.npy")
    traj, summary = retarget_motion(HumanMotion(joints, fps=20.0), default_robot())
    _accept(summary)
    assert summary["quality"]["keypoint_error_mm"]["median"] < 20.0
    assert summary["seconds"]["total"] < 10.0


@pytest.mark.parametrize("bad", [np.zeros((10, 21, 3)), np.zeros((10, 22)), np.zeros((0, 22, 3))])
def test_wrong_shapes_are_input_errors(bad):
    with pytest.raises(MotionInputError, match="expected"):
        retarget_motion(bad)


def test_nan_frames_raise_or_are_flagged():
    j = synthetic_clip("stand", 1.0)
    j[5, 3] = np.nan
    with pytest.raises(MotionInputError) as info:
        retarget_motion(j)
    assert info.value.frames == [5]
    traj, summary = retarget_motion(j, keep_going=True)
    assert traj.status[5] == STATUS_INPUT_NAN and (traj.status[[4, 6]] != STATUS_INPUT_NAN).all()
    assert np.allclose(traj.q[5], traj.q[4])
    assert summary["status_counts"]["input_nan"] == 1


def test_kit_skeleton_is_refused():
    m = HumanMotion(np.zeros((5, 21, 3)), fps=12.5, skeleton="mmm21")
    with pytest.raises(MotionInputError, match="SMPL-22"):
        retarget_motion(m)


def _corpus_clips(n: int) -> list[np.ndarray]:
    try:
        from parco.corpus.render import render
        from parco.corpus.spec import sample_clip
    except ImportError as exc:             # the corpus is another stage's; retargeting does not need it
        pytest.skip(f"procedural corpus not available ({exc})")
    rng = np.random.default_rng(0)
    return [render(sample_clip(rng)).joints for _ in range(n)]


def test_corpus_clips_meet_acceptance():
    for joints in _corpus_clips(3):
        _, summary = retarget_motion(joints)
        _accept(summary)


@pytest.mark.slow
def test_twenty_corpus_clips_meet_acceptance():
    for joints in _corpus_clips(20):
        _, summary = retarget_motion(joints)
        _accept(summary)
        assert summary["quality"]["keypoint_error_mm"]["median"] < 10.0


def test_any_mjcf_with_its_own_config(tmp_path):
    """A different MJCF (renamed bodies and sites) retargets through its own config."""
    from retarget.robots import resolve_robot

    spec = default_robot()
    renames = {"l_hand": "left_palm", "r_hand": "right_palm", "l_el_link": "left_forearm_link",
               "r_el_link": "right_forearm_link", '"parco_op3"': '"other_bot"'}
    xml, toml = spec.xml_path.read_text(), spec.config_path.read_text()
    for a, b in renames.items():
        xml, toml = xml.replace(a, b), toml.replace(a, b)
    (tmp_path / "bot.xml").write_text(xml)
    (tmp_path / "bot.toml").write_text(toml)
    other = resolve_robot(tmp_path / "bot.xml", tmp_path / "bot.toml")
    assert other.name == "other_bot" and other.servo_map_path is None
    traj, summary = retarget_motion(synthetic_clip("wave", 1.5), other)
    assert traj.robot == "other_bot" and traj.model_hash == other.model_hash()
    _accept(summary)


@pytest.mark.parametrize("frames", [1, 2])
def test_very_short_motions(frames):
    traj, summary = retarget_motion(synthetic_clip("wave", 1.0)[:frames], balance=True, smooth=True)
    assert traj.n_frames == frames and summary["quality"]["verdict"].startswith("PASS")


def test_degenerate_skeleton_is_an_input_error():
    with pytest.raises(MotionInputError, match="degenerate"):
        retarget_motion(np.zeros((5, 22, 3)))


def test_balance_trajectory_stores_the_plan_beside_the_commanded_targets(tmp_path):
    """The servo feed-forward goes into ``q`` (what is streamed); ``q_planned`` keeps the IK pose."""
    clip = synthetic_clip("wave", 1.0)
    plain, _ = retarget_motion(clip, quality=False)
    assert plain.q_planned is None                       # per-frame IK: q is the plan
    traj, s = retarget_motion(clip, balance=True, quality=False)
    assert s["sag_compensation"] is not None             # the shipped robot compensates servo sag
    assert traj.q_planned is not None and traj.q_planned.shape == traj.q.shape
    ff = np.abs(traj.q - traj.q_planned).max()
    assert 1e-3 < ff <= 0.2 + 1e-9                       # the sag offsets (clipped to 0.2 rad)
    traj.save(tmp_path / "t.npz")
    back = JointTrajectory.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.q_planned, traj.q_planned)
    assert back.content_hash() == traj.content_hash()


def test_smoothing_a_balance_plan_keeps_the_servo_feed_forward():
    """``--balance --smooth`` smooths the plan and puts the feed-forward back on the streamed targets."""
    from retarget.robot_model import load_robot

    clip = synthetic_clip("wave", 1.0)
    bal, _ = retarget_motion(clip, balance=True, quality=False)
    traj, s = retarget_motion(clip, balance=True, smooth=True, quality=False)
    assert s["mode"] == "balance+smooth" and traj.q_planned is not None
    rob = load_robot(default_robot())
    ff_before, ff_after = bal.q - bal.q_planned, traj.q - traj.q_planned
    assert np.abs(ff_after).max() > 1e-3                      # the offsets survive the smoothing
    np.testing.assert_allclose(ff_after, ff_before, atol=0.02)  # the same feed-forward (the plans differ a little)
    assert (traj.q >= rob.lower - 1e-9).all() and (traj.q <= rob.upper + 1e-9).all()
