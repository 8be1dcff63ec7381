"""The main job: text → HumanMotion (feet planted) → JointTrajectory → BalanceReport → servo stream.

This is the one module of ``parco`` that reaches into the other stages, and only
lazily inside functions, so importing it stays cheap. Each function mirrors one CLI
stage and takes and returns the stage contracts::

    from parco import pipeline
    motion = pipeline.generate("a person waves with the right hand", seed=0)   # feet planted
    traj, quality = pipeline.retarget(motion)           # dynamic gait (a walk at the human's pace)
    report = pipeline.check(traj)
    if pipeline.needs_static_fallback(quality, report):   # the dynamic walk falls: the slow static gait
        traj, quality = pipeline.retarget(motion, gait="static")
        report = pipeline.check(traj)
    summary = pipeline.stream(traj, report)            # virtual servo bus by default

``generate`` plants the stance feet of the generated motion by default
(``parco.cleanup.clean_foot_contacts`` with the robot's contact thresholds; ``clean_feet=False``
returns the model's raw output; ``cleanup()`` runs that step alone and returns its report).
``run()`` chains them, writes every contract into one folder and stops at the first
failing stage with a ``StageFailed`` error naming the stage (with several candidates, after the
next ones of the ranking failed too).
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from parco.errors import BridgeError

STAGES = ("generate", "cleanup", "retarget", "check", "stream")


class StageFailed(BridgeError):
    """A stage of ``parco run`` failed; ``stage`` names it, ``out_dir`` holds what was written."""

    exit_code = 3

    def __init__(self, stage: str, message: str, out_dir: Path | None = None, removed: Path | None = None):
        self.stage, self.message, self.out_dir = stage, message, out_dir
        where = f" (outputs so far in {out_dir})" if out_dir else \
            f" (nothing was written; {removed} was removed)" if removed else ""
        super().__init__(f"stage '{stage}' failed: {message}{where}")


@dataclass
class StageResult:
    name: str
    seconds: float
    summary: str
    ok: bool = True


@dataclass
class RunResult:
    out_dir: Path
    stages: list[StageResult] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)
    cleanup: dict | None = None      # the foot cleanup's report (``CleanupReport.to_dict``), when it ran
    # which candidate was used and which were tried before it: ``{"used", "of", "order", "tried"}``,
    # ``tried`` = [{"candidate", "gait", "stage", "reason"}] in the order tried (None with a single sample)
    candidates: dict | None = None

    @property
    def total_s(self) -> float:
        return sum(s.seconds for s in self.stages)


def _robot(robot="default"):
    from retarget.robots import resolve_robot

    return robot if hasattr(robot, "xml_path") else resolve_robot(str(robot))


_MODEL_CACHE: dict = {}


def load_model(checkpoint: str | Path | None = None):
    """The embedded default model (``checkpoint=None``) or a checkpoint directory; cached per process."""
    key = str(checkpoint) if checkpoint else "<default>"
    if key not in _MODEL_CACHE:
        if checkpoint is None:
            from parco.model_zoo import load_default

            _MODEL_CACHE[key] = load_default()
        else:
            from parco.model_zoo import load_checkpoint

            _MODEL_CACHE[key] = load_checkpoint(checkpoint)
    return _MODEL_CACHE[key]


def generate(text: str, *, seed: int | None = None, length_s: float | None = None,
             checkpoint: str | Path | None = None, clean_feet: bool = True, robot="default",
             candidates: int = 1, sampling=None):
    """Text → ``HumanMotion`` with the embedded model (or ``checkpoint``); stance feet planted
    (``cleanup``) unless ``clean_feet=False``.  ``candidates > 1`` samples that many in one batch
    and returns the one ``select_candidate`` ranks first with ``candidate_match`` (cleaned; needs ``clean_feet``).
    ``sampling``: a ``model_zoo.Sampling`` (None, or its None fields: the checkpoint's recommendation;
    ``TextToMotion.sampling``)."""
    if candidates > 1:
        if not clean_feet:
            raise BridgeError("candidates > 1 ranks cleaned motions; it needs clean_feet=True")
        pool = generate_candidates(text, candidates, seed=seed, length_s=length_s, checkpoint=checkpoint,
                                   sampling=sampling)
        return select_candidate(pool, robot, match=candidate_match(text, pool, checkpoint))[1]
    motion = load_model(checkpoint).generate_full(text, seed=seed, length_s=length_s, sampling=sampling).motion
    return cleanup(motion, robot)[0] if clean_feet else motion


MIN_CANDIDATE_S = 1.0       # a candidate shorter than this (the CLI's shortest --length) is ranked last
# ``run``'s sample count with the foot cleanup on: one batch of 4 costs ~40 ms more than one sample
# and raised the seeds 0-9 pass rate of four prompt/length settings from 29/40 to 35/40 (docs/results.md);
# ranked by text match behind the balance gate (``select_candidate(match=)``): held-out part accuracy 0.616 vs
# 0.596 for the balance-only pick, left-right 0.38 vs 0.31, the same balance-check passes (docs/results.md, session 3)
RUN_CANDIDATES = 4


def generate_candidates(text: str, n: int, *, seed: int | None = 0, length_s: float | None = None,
                        checkpoint: str | Path | None = None, sampling=None) -> list:
    """``n`` raw ``HumanMotion`` samples of one prompt from one batched sampling call (seeded;
    candidate 0 is not the single-sample result of the same seed: the batch draws its own stream). ``sampling``: as
    for ``generate``."""
    from parco.model_zoo import PromptError

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise PromptError(f"candidates must be >= 1, got {n}")
    return load_model(checkpoint).generate_batch(text, n, seed=seed, length_s=length_s, sampling=sampling)


# A candidate whose support distance exceeds the pool's best by more than this is "unbalanced" and ranked
# after every balanced one whatever its text match (0.03 m: the gap between the mean support distance of
# generated walks that pass `parco run` and of those that fail, 0.087 vs 0.117 m, parco.cleanup.support_distance)
BALANCE_SLACK_M = 0.03


def candidate_match(text: str, motions: list, checkpoint: str | Path | None = None) -> list[float] | None:
    """Text match of each candidate: cosine of the shipped corpus evaluator's text and motion embeddings
    (``CorpusEvaluator.text_match``).  None (rank by balance only) for motions of another ``checkpoint``
    than the embedded model: the evaluator knows only the embedded corpus's vocabulary and motions, so
    on HumanML3D or KIT samples its score would be out of domain; and None when the features do not fit it."""
    from parco.eval.corpus_evaluator import shipped_evaluator

    if checkpoint is not None:
        return None
    ev = shipped_evaluator()
    feats = [m.features for m in motions]
    if any(f is None or f.ndim != 2 or f.shape[1] != len(ev.mean) for f in feats):
        return None
    return [round(float(x), 4) for x in ev.text_match(text, feats)]


# Added to the balance score of a candidate with a flight: a frame where both toes are above the robot's
# contact height after the foot cleanup (``flight_frames``).  A robot played open loop cannot leave the
# ground (the retargeter stands a short flight on the lower foot and fails longer ones), so such a candidate
# ranks after every flight-free balanced one whatever its text match (0.5 > ``BALANCE_SLACK_M``) and before
# a short one (0.5 < 1); a pool where every candidate flies keeps its order.  Walk-and-wave at 5 s, seeds 0-9:
# dynamic-gait passes 8 -> 10 of 10 on the model of commit 7b2f699, part accuracy of the pick of 4 unchanged
# (docs/results.md, "parco run: the next candidate on a failed check (session 5)").
FLIGHT_COST = 0.5


def flight_frames(motion, cfg) -> int:
    """Frames of ``motion`` where both toes are more than ``cfg.height_m`` above the floor
    (``parco.cleanup.foot_measures``: the cleanup's and the retargeter's contact measure)."""
    from parco.cleanup import foot_measures

    height, _ = foot_measures(motion.joints, motion.fps)
    return int((height > cfg.height_m).all(axis=1).sum())


@dataclass(frozen=True)
class Ranking:
    """``rank_candidates``' answer: the candidates in pool order and the order to try them in."""

    order: tuple[int, ...]       # pool indices, best first (``candidate_order``)
    cleaned: tuple               # (cleaned ``HumanMotion``, ``CleanupReport``) per candidate, pool order
    scores: tuple[float, ...]    # balance score per candidate (lower is better)
    flights: tuple[int, ...]     # ``flight_frames`` per cleaned candidate
    match: tuple[float, ...] | None = None


def rank_candidates(motions: list, robot="default", *, match: list[float] | None = None) -> Ranking:
    """Clean every candidate and rank them.  Balance score: ``CleanupReport.support_distance_m`` (mean
    pelvis distance from the planted feet: the static-balance measure a quasi-static robot gait needs),
    + ``FLIGHT_COST`` for a candidate with a flight after the cleanup (``flight_frames``), +1 for
    candidates shorter than ``MIN_CANDIDATE_S``.  Order: ``candidate_order`` (without ``match``: by balance
    score; with ``match``, ``candidate_match(text, motions, checkpoint)``: the balanced candidates first,
    score within ``BALANCE_SLACK_M`` of the best, by text match)."""
    cfg = cleanup_config(robot)
    cleaned = tuple(cleanup(m, robot, cfg=cfg) for m in motions)
    flights = tuple(flight_frames(c, cfg) for c, _ in cleaned)
    scores = tuple(rep.support_distance_m + (FLIGHT_COST if f else 0.0)
                   + (1.0 if m.duration_s < MIN_CANDIDATE_S else 0.0)
                   for m, (_, rep), f in zip(motions, cleaned, flights))
    return Ranking(tuple(candidate_order(list(scores), match)), cleaned, scores, flights,
                   None if match is None else tuple(match))


def select_candidate(motions: list, robot="default", *,
                     match: list[float] | None = None) -> tuple[int, object, object, list[float]]:
    """The first of ``rank_candidates``: (index, cleaned motion, its report, every balance score)."""
    r = rank_candidates(motions, robot, match=match)
    i = r.order[0]
    return i, r.cleaned[i][0], r.cleaned[i][1], list(r.scores)


def candidate_order(scores: list[float], match: list[float] | None = None) -> list[int]:
    """Every candidate index, best first, by balance ``scores`` (lower is better) and text ``match``
    (higher is better; None: balance only): the balanced ones (within ``BALANCE_SLACK_M`` of the best
    score) by match, ties to the lower score, then the others the same way.  Stable: equal keys keep pool order."""
    if match is None:
        return sorted(range(len(scores)), key=scores.__getitem__)
    best = min(scores)
    return sorted(range(len(scores)), key=lambda k: (scores[k] > best + BALANCE_SLACK_M, -match[k], scores[k]))


def pick_candidate(scores: list[float], match: list[float] | None = None) -> int:
    """The first of ``candidate_order``: ``select_candidate``'s rule on precomputed scores."""
    return candidate_order(scores, match)[0]


def cleanup_config(robot="default"):
    """``CleanupConfig`` whose stance thresholds are the robot's retarget ``[foot]`` contact thresholds,
    so that the retargeter's contact rule sees every planted foot in contact."""
    from parco.cleanup import CleanupConfig
    from retarget.config import load_config

    foot = load_config(_robot(robot).config_path).foot
    return CleanupConfig(height_m=foot.contact_height_m, speed_m_s=foot.contact_speed_m_s)


def cleanup(motion, robot="default", *, cfg=None):
    """``HumanMotion`` → (``HumanMotion`` with the stance feet planted, ``CleanupReport``)."""
    from parco.cleanup import clean_foot_contacts

    return clean_foot_contacts(motion, cfg or cleanup_config(robot))


def retarget(motion, robot="default", *, balance: bool = True, keep_going: bool = False, gait: str = "dynamic",
             retime: float | None = None):
    """``HumanMotion`` → (``JointTrajectory``, quality summary dict) on ``robot``.  ``gait``: the
    balance mode's plan for a clip with steps, "dynamic" (human pace) or "static" (the slow
    fallback); the summary's ``gait_plan`` says which one was used (None: no steps).  ``retime``: slow
    the whole motion by this factor instead (``retarget_motion``'s; ``REACH_RETIME``)."""
    from retarget.api import retarget_motion

    return retarget_motion(motion, _robot(robot), balance=balance, keep_going=keep_going, gait=gait, retime=retime)


# ``run``'s last fallback: a candidate whose retarget has a frame out of the robot's reach at the human's pace is
# re-planned once slowed this much. The servos' speed bound is what puts it out of reach when the human moves fast:
# "a man raises both arms" (seed 0, both arms drawn as mirror images) has frame 6 at 0.103 m RMS keypoint error
# (limit 0.10) and its wrists 0.24 m behind (95th percentile) at human pace; slowed x2 it passes with them 0.115 m
# behind, x3 0.077 m (session 17).
REACH_RETIME = 3.0


def out_of_reach(exc: BaseException) -> bool:
    """Whether a failed stage's cause is a retarget frame out of reach (``IKFailed`` "unreachable")."""
    from retarget.solver import IKFailed

    cause = exc.__cause__ if not isinstance(exc, IKFailed) else exc
    return isinstance(cause, IKFailed) and cause.status == "unreachable"


def needs_static_fallback(summary: dict, report) -> bool:
    """True when ``report`` (the check of a trajectory whose retarget summary is ``summary``) failed
    on a dynamic-gait plan: ``run`` then re-plans once with the static gait and checks again.
    The one place of that rule (``benchmarks/sim.py`` uses it too)."""
    return (not report.passed) and summary.get("gait_plan") == "dynamic"


def plan_record(summary: dict, fallback_from: dict | None = None) -> dict:
    """What ``run`` stores as ``BalanceReport.extra["retarget"]``: the gait plan, the retime factor
    and, after a fallback, the dynamic attempt's verdict."""
    out = {"gait_plan": summary.get("gait_plan"), "retime_factor": summary.get("retime_factor")}
    if fallback_from is not None:
        out["fallback_from"] = fallback_from
    return out


def check(traj, robot="default", *, settings=None):
    """``JointTrajectory`` → ``BalanceReport`` (MuJoCo kinematic + dynamic checks)."""
    from sim.api import check_trajectory

    return check_trajectory(traj, _robot(robot), settings=settings)


def stream(traj, report, robot="default", *, port: str = "virtual", baud: int = 2_000_000,
           log_path: str | Path = "stream_log.jsonl", force: bool = False, realtime: bool = True):
    """Stream ``traj`` to the servos of ``robot`` (the in-process virtual bus by default)."""
    from hardware.api import stream_trajectory

    report_dict = report.to_dict() if hasattr(report, "to_dict") else report
    return stream_trajectory(traj, _robot(robot).servo_map_path, port=port, baud=baud, report=report_dict,
                             force=force, log_path=log_path, realtime=realtime)


# result.files keys of one candidate's retarget and check (dropped when the next candidate is tried)
ATTEMPT_FILES = ("trajectory", "report", "html", "video")


def _first_clause(reason: str, limit: int = 90) -> str:
    """The head of a failure reason for a one-line summary ("cop_on_edge at t=4.73 s: contact CoP ..." ->
    "cop_on_edge at t=4.73 s"); the full reason stays in ``RunResult.candidates`` and ``report.json``."""
    head = (reason.splitlines() or [""])[0].split(": ")[0]
    return head if len(head) <= limit else head[:limit - 3] + "..."


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "motion"


def run(text: str, *, out_dir: str | Path | None = None, robot="default", port: str | None = "virtual",
        baud: int = 2_000_000, seed: int | None = 0, length_s: float | None = None, balance: bool = True,
        render: bool = False, checkpoint: str | Path | None = None, force: bool = False,
        realtime: bool = True, clean_feet: bool = True, candidates: int | None = None,
        sampling=None, echo: Callable[[str], None] | None = print) -> RunResult:
    """Run every stage, writing all contracts into ``out_dir``; raise ``StageFailed`` at the first failure.

    ``motion.npz`` is the motion that was retargeted: with ``clean_feet`` (default) the stance
    feet are planted (``cleanup`` stage) and the model's raw output is kept as ``motion_raw.npz``.
    ``candidates > 1``: the generate stage samples that many in one batch and the cleanup stage
    ranks them (``rank_candidates`` with the text match) and keeps the first (its raw form is
    ``motion_raw.npz``); when it fails ``retarget`` or ``check``, the next of that ranking replaces it,
    files included, until one passes: first every candidate on the dynamic gait (human pace), then the
    slow static gait of those whose dynamic plan failed the check and the whole motion slowed ``REACH_RETIME``
    times of those whose retarget had a frame out of reach, in ranking order (``StageFailed``
    when none passes; ``RunResult.candidates`` and ``report.json`` ``extra.candidate`` say which was
    used and why the attempts before failed; ``force`` keeps the first).  A single sample re-plans on
    the static gait, or slowed, at once.  Default ``RUN_CANDIDATES`` with the cleanup, 1 without.
    ``sampling``: as for ``generate``."""
    if candidates is None:
        candidates = RUN_CANDIDATES if clean_feet else 1
    if not (isinstance(candidates, int) and candidates >= 1):
        raise BridgeError(f"--candidates is {candidates!r}; expected a whole number >= 1 (1 = a single sample)")
    if candidates > 1 and not clean_feet:
        raise BridgeError("--candidates ranks cleaned motions; drop --no-foot-cleanup or use --candidates 1")
    from parco.model_zoo import DEFAULT_DIR, Sampling, check_length, clean_prompt

    if sampling is not None and not isinstance(sampling, Sampling):
        raise BridgeError(f"sampling is {sampling!r}; expected a parco.model_zoo.Sampling or None")
    if sampling is not None and sampling.greedy and candidates > 1:
        raise BridgeError(f"--greedy decodes one motion, {candidates} candidates need categorical sampling; "
                          "add --candidates 1 or drop --greedy")
    clean_prompt(text)            # bad input fails here, before the run directory exists
    check_length(length_s)
    where = Path(checkpoint or DEFAULT_DIR)
    if sampling is not None and (where / "config.json").is_file():
        # e.g. guidance on a model trained without null conditions, from config.json only (a missing checkpoint
        # fails in the generate stage)
        from parco.checkpoint import read_extra

        sampling.resolve(read_extra(where), str(checkpoint or "default"))
    out = Path(out_dir) if out_dir else Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}_{_slug(text)}"
    made = [d for d in (out, *out.parents) if not d.exists()]     # the directories this call makes, deepest first
    out.mkdir(parents=True, exist_ok=True)
    result = RunResult(out_dir=out)
    say = echo or (lambda _s: None)

    def failed(name: str, message: str) -> StageFailed:
        """The stage's failure; the directories this call made are removed when nothing was written."""
        if made and not any(out.iterdir()):
            for d in made:
                d.rmdir()
            return StageFailed(name, message, removed=out)   # the banner named it
        return StageFailed(name, message, out)

    def stage(name: str, fn):
        t0 = time.perf_counter()
        try:
            value, summary, ok = fn()
        except BridgeError as exc:
            result.stages.append(StageResult(name, time.perf_counter() - t0, str(exc), ok=False))
            say(f"  {name:<9} FAILED after {time.perf_counter() - t0:5.2f} s")
            raise failed(name, str(exc)) from exc
        dt = time.perf_counter() - t0
        result.stages.append(StageResult(name, dt, summary, ok))
        say(f"  {name:<9} {dt:6.2f} s  {summary}")
        if not ok:
            raise failed(name, summary)
        return value

    robot_spec = _robot(robot)

    def do_generate():
        if candidates > 1:
            pool = generate_candidates(text, candidates, seed=seed, length_s=length_s, checkpoint=checkpoint,
                                       sampling=sampling)
            frames = "/".join(str(m.n_frames) for m in pool)
            return pool, f"{candidates} candidates in one batch, {frames} frames", True
        motion = generate(text, seed=seed, length_s=length_s, checkpoint=checkpoint, clean_feet=False,
                          sampling=sampling)
        path = out / ("motion_raw.npz" if clean_feet else "motion.npz")
        motion.save(path)
        result.files["motion_raw" if clean_feet else "motion"] = path
        return motion, f"{motion.n_frames} frames ({motion.duration_s:.1f} s) -> {path}", True

    ranking: dict = {}

    def use_candidate(i: int, rep) -> Path:
        """Write candidate ``i``'s raw and cleaned motion; drop what an earlier candidate's retarget and check
        wrote, so that the out dir never mixes two candidates' contracts."""
        for key in ATTEMPT_FILES:
            path = result.files.pop(key, None)
            if path is not None:
                Path(path).unlink(missing_ok=True)
        for png in out.glob("plot_*.png"):
            png.unlink()
        raw, cleaned = ranking["pool"][i], ranking["r"].cleaned[i][0]
        raw.save(out / "motion_raw.npz")
        result.files["motion_raw"] = out / "motion_raw.npz"
        path = write_motion(cleaned)
        result.cleanup = rep.to_dict() | {"candidate": i, "candidate_scores": list(ranking["r"].scores),
                                          "candidate_match": match_list(), "candidate_order": list(ranking["r"].order),
                                          "flight_frames": list(ranking["r"].flights)}
        return path

    def write_motion(cleaned) -> Path:
        path = out / "motion.npz"
        cleaned.save(path)
        result.files["motion"] = path
        return path

    def match_list():
        m = ranking["r"].match
        return None if m is None else list(m)

    def do_cleanup():
        if candidates > 1:
            r = rank_candidates(motion, robot_spec, match=candidate_match(text, motion, checkpoint))
            ranking.update(pool=motion, r=r)
            i = r.order[0]
            cleaned, rep = r.cleaned[i]
            path = use_candidate(i, rep)
            match = match_list()
            pick = (f"candidate {i} of {candidates}, {cleaned.n_frames} frames ({cleaned.duration_s:.1f} s) "
                    "(support distance " + " / ".join(f"{c.support_distance_m:.3f}" for _, c in r.cleaned) + " m"
                    + (", text match " + " / ".join(f"{x:.3f}" for x in match) if match else "")
                    + (", flight frames " + " / ".join(map(str, r.flights)) if any(r.flights) else "")
                    + "; order " + ",".join(map(str, r.order)) + "); ")
            return cleaned, f"{pick}{rep.summary()} -> {path}", True
        cleaned, rep = cleanup(motion, robot_spec)
        result.cleanup = rep.to_dict()
        return cleaned, f"{rep.summary()} -> {write_motion(cleaned)}", True

    # the current attempt: gait, retime (None: the plan's own; REACH_RETIME: slowed for reach), fallback_from (the
    # dynamic verdict a static plan replaces), static_from (set by a failed dynamic check), replan (re-plan static at
    # once), summary, report
    plan: dict = {"gait": "dynamic", "retime": None, "fallback_from": None, "static_from": None, "replan": True}

    def do_retarget():
        traj, quality = retarget(motion, robot_spec, balance=balance, gait=plan["gait"], retime=plan["retime"])
        plan["summary"] = quality
        path = out / "traj.npz"
        traj.save(path)
        result.files["trajectory"] = path
        q = quality.get("quality", {})
        dev = quality.get("deviation", {})
        sup = quality.get("support", {})
        gait = quality.get("gait_plan")
        mode = quality.get("mode", "?") + (f", {gait} gait" if gait else "")
        if gait and plan["fallback_from"]:
            mode += " (fallback)"
        if plan["retime"]:
            mode += f", slowed x{plan['retime']:g} to stay within reach"
        parts = [f"{traj.n_frames} frames on {traj.robot} ({mode})"]
        pose = q.get("pose_error_mm", {}).get("median")
        if balance and isinstance(pose, (int, float)):     # the path is re-planned: the pose is what is judged
            parts.append(f"pose error median {pose:.1f} mm")
        elif isinstance(dev.get("keypoint_error_median_mm_after"), (int, float)):
            parts.append(f"keypoint error median {dev['keypoint_error_median_mm_after']:.1f} mm")
        retime = quality.get("retime_factor")
        if balance and isinstance(retime, (int, float)):
            parts.append(f"retime x{retime:.2f}" + (" (slowed for balance)" if retime > 1.0 and not plan["retime"]
                                                    else ""))
        if isinstance(sup.get("zmp_margin_min_mm_after"), (int, float)):    # None on a clip without support
            parts.append(f"min ZMP margin {sup['zmp_margin_min_mm_after']:.0f} mm")
        path_dev = q.get("path_deviation_mm", {}).get("max")
        if balance and isinstance(path_dev, (int, float)) and path_dev >= 10.0:
            parts.append(f"path behind the human's by up to {path_dev / 10:.0f} cm")
        verdict = str(q.get("verdict", "")).split(":")[0]
        if verdict:
            parts.append(f"quality {verdict}")
        return traj, ", ".join(parts) + f" -> {path}", True

    def do_check():
        plan["report"] = None
        report = check(traj, robot_spec)
        summ = plan.get("summary", {})
        extra = {**report.extra, "retarget": plan_record(summ, plan["fallback_from"])}
        if result.candidates is not None:
            extra["candidate"] = {"index": result.candidates["used"], "of": result.candidates["of"],
                                  "failed_before": list(result.candidates["tried"])}
        report = replace(report, extra=extra)
        path = out / "report.json"
        report.save(path)
        result.files["report"] = path
        from sim.report import write_html

        video = None
        if render:
            from sim.render import render_video

            video = render_video(traj, robot_spec, out / "robot.mp4", report=report)
            result.files["video"] = Path(video)
        html = write_html(out, traj, report, video=video)
        result.files["html"] = Path(html)
        plan["report"] = report
        verdict = "PASS" if report.passed else f"FAIL ({report.reason})"
        if needs_static_fallback(summ, report) and not force:
            plan["static_from"] = {"gait": "dynamic", "passed": False, "reason": report.reason,
                                   "retime_factor": summ.get("retime_factor")}
            if plan["replan"]:
                return report, f"balance {verdict} with the dynamic gait -> re-planning with the static gait", True
            return report, (f"balance {verdict} with the dynamic gait (its static gait comes after the other "
                            f"candidates' dynamic plans)"), False
        return report, f"balance {verdict} -> {path}", bool(report.passed) or force

    def do_stream():
        path = out / "stream_log.jsonl"
        summary = stream(traj, report, robot_spec, port=port, baud=baud, log_path=path, force=force,
                         realtime=realtime)
        result.files["stream_log"] = path
        cycles = summary.get("cycles", "?")
        rate = summary.get("rate_hz")
        rate_s = f" at {rate:.0f} Hz" if isinstance(rate, (int, float)) else ""
        return summary, f"{cycles} cycles to {port}{rate_s} -> {path}", not summary.get("errors")

    def attempt(static_from: dict | None = None, replan: bool = True, retime: float | None = None):
        """Retarget and check the current motion; StageFailed when it fails.  On the dynamic gait by default, and
        with ``replan`` a failed dynamic plan is re-planned once on the static gait; ``static_from`` (the dynamic
        attempt's verdict): on the static gait only; ``retime``: the whole motion slowed that much.
        ``plan["static_from"]`` is set when the dynamic plan failed the check (the static gait may pass)."""
        nonlocal traj, report
        plan.update(gait="static" if static_from else "dynamic", fallback_from=static_from, report=None,
                    static_from=None, replan=replan, retime=retime)
        traj = stage("retarget", do_retarget)
        report = stage("check", do_check)
        if replan and plan["static_from"] is not None:   # once
            plan.update(gait="static", fallback_from=plan["static_from"])
            traj = stage("retarget", do_retarget)
            report = stage("check", do_check)
        return traj, report

    traj = report = None
    say(f"parco run: {text!r} -> {out}")
    motion = stage("generate", do_generate)
    if clean_feet:
        motion = stage("cleanup", do_cleanup)
    if not ranking:
        try:
            traj, report = attempt()
        except StageFailed as exc:
            if force or not out_of_reach(exc):
                raise
            say(f"  retarget out of reach at the human's pace -> re-planning slowed x{REACH_RETIME:g}")
            traj, report = attempt(replan=False, retime=REACH_RETIME)
    else:
        # the dynamic gait of every candidate in ranking order first, then the slow static gait of those whose
        # dynamic plan failed the check and the slowed motion of those out of reach, in the same order (not with
        # --force: the first candidate only)
        order = ranking["r"].order
        result.candidates = {"used": order[0], "of": candidates, "order": list(order), "tried": []}
        # (candidate, its failed dynamic attempt when on the static gait, the retime factor when slowed for reach)
        queue: list = [(i, None, None) for i in order]
        n = 0
        while True:
            i, static_from, retime = queue[n]
            rank = order.index(i) + 1
            if n:
                motion, rep = ranking["r"].cleaned[i]
                result.candidates["used"] = i
                path = use_candidate(i, rep)
                if static_from:
                    say(f"  static    candidate {i} of {candidates} (rank {rank}), {motion.n_frames} frames, on the "
                        f"static gait (its dynamic plan failed): {rep.summary()} -> {path}")
                elif retime:
                    say(f"  slowed    candidate {i} of {candidates} (rank {rank}), {motion.n_frames} frames, slowed "
                        f"x{retime:g} (out of reach at the human's pace): {rep.summary()} -> {path}")
                else:
                    say(f"  next      candidate {i} of {candidates} (rank {rank}), {motion.n_frames} frames: "
                        f"{rep.summary()} -> {path}")
            try:
                traj, report = attempt(static_from, replan=False, retime=retime)
                break
            except StageFailed as exc:
                if force:       # --force keeps the first candidate: no next one after any failure
                    raise
                checked = exc.stage == "check" and plan.get("report") is not None
                why = plan["report"].reason if checked else exc.message
                result.candidates["tried"].append({"candidate": i, "gait": plan["gait"], "stage": exc.stage,
                                                   "reason": why, **({"retime": retime} if retime else {})})
                if plan["static_from"] is not None:
                    queue.append((i, plan["static_from"], None))
                elif retime is None and out_of_reach(exc):
                    queue.append((i, None, REACH_RETIME))
                n += 1
                if n == len(queue):
                    tried = "; ".join(f"{t['candidate']} ({t['gait']} gait"
                                      + (f" slowed x{t['retime']:g}" if t.get("retime") else "")
                                      + f", {t['stage']}: {_first_clause(t['reason'])})"
                                      for t in result.candidates["tried"])
                    raise StageFailed(exc.stage, f"all {candidates} candidates failed, in the order tried: {tried}; "
                                      f"the out dir holds candidate {i}'s contracts", out) from exc
                nxt = (f"candidate {queue[n][0]} on the static gait" if queue[n][1] else
                       f"candidate {queue[n][0]} slowed x{queue[n][2]:g}" if queue[n][2] else "the next in the ranking")
                slowed = f" slowed x{retime:g}" if retime else ""
                say(f"  candidate {i} failed the {exc.stage} stage on the {plan['gait']} gait{slowed}; trying {nxt}")
        if len(result.candidates["tried"]):
            how = f"{plan['gait']} gait" + (f", slowed x{plan['retime']:g}" if plan["retime"] else "")
            say(f"  candidate {result.candidates['used']} of {candidates} ({how}) used after "
                + ", ".join(f"{t['candidate']} ({t['gait']} {t['stage']})" for t in result.candidates["tried"])
                + " failed")
    if port:
        stage("stream", do_stream)
    say(f"  total     {result.total_s:6.2f} s")
    return result


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Text to a sim-validated robot motion streamed to servos.")
    p.add_argument("text", help="what the person should do, in English")
    p.add_argument("--robot", default="default", help="'default' or an MJCF humanoid PATH.xml")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<time>_<text>)")
    p.add_argument("--stream", default="virtual",
                   help="'virtual' (in-process servo emulator), a serial PORT, or 'none' to skip streaming")
    p.add_argument("--baud", type=int, default=2_000_000, help="bus baud rate (default 2000000)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    p.add_argument("--length", type=float, default=None, help="motion length in seconds, 1-10 (default: model decides)")
    p.add_argument("--no-balance", action="store_true", help="retarget without the balance-aware mode")
    p.add_argument("--no-foot-cleanup", action="store_true",
                   help="retarget the model's raw motion (default: stance feet are planted first, parco.cleanup)")
    p.add_argument("--candidates", type=int, default=None, metavar="N",
                   help=f"sample N motions in one batch and keep the best match of the text (corpus evaluator) "
                        f"among those whose pelvis stays within {BALANCE_SLACK_M * 100:.0f} cm of the most balanced "
                        f"one's distance from the planted feet, flights ranked last (parco.pipeline.rank_candidates); "
                        f"when it fails retargeting or the balance check, the next one of that ranking is tried: "
                        f"every candidate on the dynamic gait first, then the slow static gait of those whose "
                        f"dynamic plan failed. Default {RUN_CANDIDATES} (1 with --no-foot-cleanup)")
    from parco.model_zoo import add_sampling_arguments

    add_sampling_arguments(p.add_argument_group("sampling of the text model (parco generate's flags; --greedy needs "
                                                "--candidates 1)"))
    p.add_argument("--render", action="store_true", help="also render an MP4 of the simulated robot")
    p.add_argument("--checkpoint", type=Path, default=None, help="a ParCo checkpoint folder instead of the embedded model")
    p.add_argument("--force", action="store_true",
                   help="stream the first candidate even if the balance check fails (no static fallback, no next "
                        "candidate; dangerous on hardware)")
    return p


def main(args: argparse.Namespace) -> int:
    from parco.model_zoo import Sampling

    port = None if args.stream == "none" else args.stream
    try:
        sampling = Sampling.from_args(args)       # a bad sampling flag: one line before any work
        run(args.text, out_dir=args.out, robot=args.robot, port=port, baud=args.baud, seed=args.seed,
            length_s=args.length, balance=not args.no_balance, render=args.render, checkpoint=args.checkpoint,
            force=args.force, clean_feet=not args.no_foot_cleanup, candidates=args.candidates,
            sampling=sampling)
    except StageFailed as exc:
        print(f"parco run: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0
