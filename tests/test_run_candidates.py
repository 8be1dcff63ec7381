"""``parco run`` with several candidates: the next one in the ranking when one fails; the flight cost of the ranking.

The pools are real small motions (synthetic walks, cleaned, retargeted and checked for real); only the
verdict of chosen checks is forced, through the public ``pipeline.check``."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from parco import pipeline
from parco.motion import HumanMotion
from retarget.synthetic import synthetic_clip
from retarget.trajectory import JointTrajectory

FPS = 20.0
TEXT = "a person walks forward"


def _walk(seconds: float, seed: int) -> HumanMotion:
    return HumanMotion(joints=synthetic_clip("walk", seconds, fps=FPS, seed=seed), fps=FPS, text=TEXT)


@pytest.fixture
def pool(monkeypatch):
    """Two walks of different lengths (so the files tell them apart) as the generate stage's batch."""
    walks = [_walk(1.5, 1), _walk(1.8, 2)]
    monkeypatch.setattr(pipeline, "generate_candidates", lambda *a, **k: list(walks))
    return walks


def _failing_checks(monkeypatch, fail):
    """Wrap the real check: ``fail(k)`` (k = 0, 1, ... in call order) forces a failed verdict."""
    real, calls = pipeline.check, []

    def check(traj, robot="default", *, settings=None):
        rep = real(traj, robot, settings=settings)
        calls.append(traj.n_frames)
        if fail(len(calls) - 1):
            why = f"falls at t=0.50 s: forced by the test ({len(calls)})"
            return dataclasses.replace(rep, passed=False, reason=why)
        return rep

    monkeypatch.setattr(pipeline, "check", check)
    return calls


def _contracts_agree(out, raw_frames: int):
    """motion_raw/motion/traj/report in ``out`` all belong to one candidate (of ``raw_frames`` frames)."""
    raw, motion = HumanMotion.load(out / "motion_raw.npz"), HumanMotion.load(out / "motion.npz")
    assert raw.n_frames == motion.n_frames == raw_frames
    traj = JointTrajectory.load(out / "traj.npz")
    report = json.loads((out / "report.json").read_text())
    assert report["trajectory_hash"] == traj.content_hash()
    return report


def test_run_takes_the_next_candidate_on_the_dynamic_gait_before_any_static_gait(tmp_path, pool, monkeypatch):
    order = pipeline.rank_candidates(pool).order
    first, second = order
    calls = _failing_checks(monkeypatch, lambda k: k == 0)     # candidate `first`'s dynamic plan
    lines = []
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=lines.append, candidates=2)
    assert len(calls) == 2                                     # no static plan of `first` in between
    assert res.candidates["used"] == second and res.candidates["order"] == [first, second]
    assert res.candidates["tried"] == [{"candidate": first, "gait": "dynamic", "stage": "check",
                                        "reason": "falls at t=0.50 s: forced by the test (1)"}]
    assert [s.name for s in res.stages] == ["generate", "cleanup", "retarget", "check", "retarget", "check"]
    text = "\n".join(lines)
    assert f"candidate {first} failed the check stage on the dynamic gait; trying the next in the ranking" in text
    assert f"next      candidate {second} of 2 (rank 2)" in text
    assert f"candidate {second} of 2 (dynamic gait) used after {first} (dynamic check) failed" in text
    report = _contracts_agree(tmp_path / "r", pool[second].n_frames)
    assert report["passed"] is True
    assert report["extra"]["retarget"]["gait_plan"] == "dynamic" and "fallback_from" not in report["extra"]["retarget"]
    assert report["extra"]["candidate"]["index"] == second
    assert [t["candidate"] for t in report["extra"]["candidate"]["failed_before"]] == [first]
    assert res.cleanup["candidate"] == second


def test_the_static_gait_follows_every_failed_dynamic_plan_in_ranking_order(tmp_path, pool, monkeypatch):
    order = pipeline.rank_candidates(pool).order
    first, second = order
    calls = _failing_checks(monkeypatch, lambda k: k < 2)      # both dynamic plans
    lines = []
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=lines.append, candidates=2)
    assert len(calls) == 3 and calls[2] > calls[0]             # `first` again, on the slower static plan
    assert res.candidates["used"] == first
    assert [(t["candidate"], t["gait"]) for t in res.candidates["tried"]] == [(first, "dynamic"), (second, "dynamic")]
    text = "\n".join(lines)
    assert f"candidate {second} failed the check stage on the dynamic gait; trying candidate {first} on the " \
           "static gait" in text
    assert f"static    candidate {first} of 2 (rank 1), {pool[first].n_frames} frames, on the static gait" in text
    assert "static gait (fallback)" in text
    report = _contracts_agree(tmp_path / "r", pool[first].n_frames)
    assert report["passed"] is True
    plan = report["extra"]["retarget"]
    assert plan["gait_plan"] == "static"
    assert plan["fallback_from"]["gait"] == "dynamic" and plan["fallback_from"]["reason"].endswith("test (1)")
    assert report["extra"]["candidate"]["index"] == first
    assert res.cleanup["candidate"] == first


def test_a_single_sample_re_plans_on_the_static_gait_at_once(tmp_path, monkeypatch):
    walk = _walk(1.5, 1)
    monkeypatch.setattr(pipeline, "generate", lambda *a, **k: walk)
    calls = _failing_checks(monkeypatch, lambda k: k == 0)
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=None, candidates=1, clean_feet=False)
    assert len(calls) == 2 and res.candidates is None
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["passed"] is True and report["extra"]["retarget"]["gait_plan"] == "static"
    assert report["extra"]["retarget"]["fallback_from"]["reason"].endswith("test (1)")


def test_a_passing_first_candidate_is_the_only_one_retargeted(tmp_path, pool, monkeypatch):
    calls = _failing_checks(monkeypatch, lambda k: False)
    lines = []
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=lines.append, candidates=2)
    assert len(calls) == 1 and res.candidates["tried"] == []
    assert res.candidates["used"] == res.candidates["order"][0]
    assert not any("next  " in line or "used after" in line for line in lines)


def test_all_candidates_failing_is_one_line_error_and_the_out_dir_holds_the_last(tmp_path, pool, monkeypatch, capsys):
    _failing_checks(monkeypatch, lambda k: True)
    out = tmp_path / "r"
    args = pipeline.build_parser("parco run").parse_args([TEXT, "--out", str(out), "--stream", "none",
                                                         "--candidates", "2"])
    assert pipeline.main(args) == pipeline.StageFailed.exit_code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    order = pipeline.rank_candidates(pool).order
    assert "stage 'check' failed: all 2 candidates failed, in the order tried: " in err[0]
    tried = [f"{order[0]} (dynamic gait, check: falls at t=0.50 s)", f"{order[1]} (dynamic gait, check: falls",
             f"{order[0]} (static gait, check: falls", f"{order[1]} (static gait, check: falls"]
    at = [err[0].index(t) for t in tried]
    assert at == sorted(at) and f"candidate {order[1]}'s contracts" in err[0]
    report = _contracts_agree(out, pool[order[1]].n_frames)
    assert report["passed"] is False and report["extra"]["candidate"]["index"] == order[1]
    assert not (out / "stream_log.jsonl").exists()


def test_a_later_retarget_failure_leaves_no_earlier_candidates_trajectory(tmp_path, pool, monkeypatch):
    """Both dynamic plans fail the check, both static plans fail retargeting: no traj/report of an earlier attempt
    stays."""
    from retarget.errors import RetargetError

    _failing_checks(monkeypatch, lambda k: True)
    real, n = pipeline.retarget, []

    def retarget(motion, *a, **k):
        n.append(motion.n_frames)
        if len(n) > 2:                            # after both candidates' dynamic plans
            raise RetargetError("the IK diverged: forced by the test")
        return real(motion, *a, **k)

    monkeypatch.setattr(pipeline, "retarget", retarget)
    out = tmp_path / "r"
    with pytest.raises(pipeline.StageFailed) as info:
        pipeline.run(TEXT, out_dir=out, port=None, echo=None, candidates=2)
    assert info.value.stage == "retarget" and "\n" not in str(info.value)
    last = pipeline.rank_candidates(pool).order[1]
    assert HumanMotion.load(out / "motion.npz").n_frames == pool[last].n_frames
    for name in ("traj.npz", "report.json", "report.html"):
        assert not (out / name).exists(), name
    assert not list(out.glob("plot_*.png"))


def test_force_keeps_the_first_candidate(tmp_path, pool, monkeypatch):
    calls = _failing_checks(monkeypatch, lambda k: True)
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=None, candidates=2, force=True)
    assert len(calls) == 1 and res.candidates["used"] == res.candidates["order"][0] and res.candidates["tried"] == []


def test_force_tries_no_next_candidate_after_a_retarget_failure(tmp_path, pool, monkeypatch):
    from retarget.errors import RetargetError

    n = []

    def retarget(motion, *a, **k):
        n.append(motion.n_frames)
        raise RetargetError("the IK diverged: forced by the test")

    monkeypatch.setattr(pipeline, "retarget", retarget)
    with pytest.raises(pipeline.StageFailed) as info:
        pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=None, candidates=2, force=True)
    assert info.value.stage == "retarget" and len(n) == 1 and "all 2 candidates" not in str(info.value)


def test_candidate_order_ranks_every_candidate_and_starts_with_the_pick():
    scores = [0.10, 0.11, 0.10 + pipeline.BALANCE_SLACK_M + 0.01, 1.05]
    match = [0.2, 0.5, 0.9, 0.1]
    assert pipeline.candidate_order(scores) == [0, 1, 2, 3]
    assert pipeline.candidate_order(scores, match) == [1, 0, 2, 3]     # balanced by match, then the rest by match
    assert pipeline.candidate_order(scores, match)[0] == pipeline.pick_candidate(scores, match)
    assert pipeline.candidate_order([0.1, 0.1], [0.3, 0.3]) == [0, 1]   # equal keys: pool order


def _flying(walk: HumanMotion, frames=slice(10, 14), lift=0.12) -> HumanMotion:
    j = walk.joints.copy()
    j[frames, :, 1] += lift                     # the whole body off the floor for 4 frames (y up)
    return dataclasses.replace(walk, joints=j)


def test_a_flight_after_the_cleanup_costs_FLIGHT_COST():
    walk = _walk(2.0, 1)
    cfg = pipeline.cleanup_config()
    assert pipeline.flight_frames(walk, cfg) == 0
    assert pipeline.flight_frames(_flying(walk), cfg) == 4
    r = pipeline.rank_candidates([_flying(walk), walk], match=[0.9, 0.1])
    assert r.flights[0] > 0 and r.flights[1] == 0
    # the flight costs more than the balance slack: the better text match loses to the flight-free walk
    assert pipeline.FLIGHT_COST > pipeline.BALANCE_SLACK_M and r.order == (1, 0)
    assert np.isclose(r.scores[0] - r.scores[1],
                      pipeline.FLIGHT_COST + r.cleaned[0][1].support_distance_m - r.cleaned[1][1].support_distance_m)
    # ... but less than a short clip's cost; a pool where every candidate flies is ranked as without the cost
    short = dataclasses.replace(walk, joints=walk.joints[:12])
    assert pipeline.rank_candidates([short, _flying(walk)]).order == (1, 0)
    both = pipeline.rank_candidates([_flying(walk), _flying(_walk(2.0, 2))], match=[0.1, 0.9])
    assert all(both.flights)
    assert list(both.order) == pipeline.candidate_order([x - pipeline.FLIGHT_COST for x in both.scores], [0.1, 0.9])


def _out_of_reach_at_human_pace(monkeypatch):
    """Wrap the real retarget: at the plan's own pace (no ``retime``) every candidate has a frame out of reach, as
    the fast two-arm raises of session 17 had; slowed, the real retarget runs. Returns the retime of each call."""
    from retarget.solver import IKFailed

    real, calls = pipeline.retarget, []

    def retarget(motion, *a, retime=None, **k):
        calls.append(retime)
        if retime is None:
            raise IKFailed(6, "unreachable", {"residual_m": 0.1031, "max_residual_m": 0.1})
        return real(motion, *a, retime=retime, **k)

    monkeypatch.setattr(pipeline, "retarget", retarget)
    return calls


def test_a_candidate_out_of_reach_at_the_human_pace_is_re_planned_slowed_after_every_candidate(tmp_path, pool,
                                                                                                monkeypatch):
    calls = _out_of_reach_at_human_pace(monkeypatch)
    order = pipeline.rank_candidates(pool).order
    lines = []
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=lines.append, candidates=2)
    assert calls == [None, None, pipeline.REACH_RETIME]          # both at human pace first, then the first slowed
    assert res.candidates["used"] == order[0]
    assert [(t["candidate"], t["stage"]) for t in res.candidates["tried"]] == [(order[0], "retarget"),
                                                                               (order[1], "retarget")]
    text = "\n".join(lines)
    assert f"trying candidate {order[0]} slowed x3" in text and f"slowed    candidate {order[0]} of 2 (rank 1)" in text
    assert "slowed x3 to stay within reach" in text and "slowed for balance" not in text
    assert f"candidate {order[0]} of 2 (dynamic gait, slowed x3) used after" in text
    report = _contracts_agree(tmp_path / "r", pool[order[0]].n_frames)
    assert report["passed"] is True and report["extra"]["retarget"]["retime_factor"] == pipeline.REACH_RETIME
    traj = JointTrajectory.load(tmp_path / "r" / "traj.npz")
    assert traj.n_frames >= (pool[order[0]].n_frames - 1) * pipeline.REACH_RETIME     # (+ the frames to settle)


def test_a_single_sample_out_of_reach_is_re_planned_slowed_at_once_and_other_failures_are_not(tmp_path, monkeypatch):
    from retarget.errors import RetargetError

    walk = _walk(1.5, 1)
    monkeypatch.setattr(pipeline, "generate", lambda *a, **k: walk)
    calls = _out_of_reach_at_human_pace(monkeypatch)
    res = pipeline.run(TEXT, out_dir=tmp_path / "r", port=None, echo=None, candidates=1, clean_feet=False)
    assert calls == [None, pipeline.REACH_RETIME] and res.candidates is None
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["passed"] is True and report["extra"]["retarget"]["retime_factor"] == pipeline.REACH_RETIME

    def diverges(motion, *a, **k):
        calls.append("diverged")
        raise RetargetError("the IK diverged: forced by the test")

    monkeypatch.setattr(pipeline, "retarget", diverges)
    calls.clear()
    with pytest.raises(pipeline.StageFailed):
        pipeline.run(TEXT, out_dir=tmp_path / "r2", port=None, echo=None, candidates=1, clean_feet=False)
    assert calls == ["diverged"]                                  # no slowed plan for another kind of failure
