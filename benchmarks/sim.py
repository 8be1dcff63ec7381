"""Simulation benchmark: validation speed, render fps, and the feasibility table by behaviour.

    python benchmarks/sim.py                       # speed + render + feasibility (2 clips per behaviour)
    python benchmarks/sim.py --per-behaviour 5 --corpus DIR   # clips from a built corpus (parco corpus build)
    python benchmarks/sim.py --skip-feasibility    # speed and render only (no retargeting)

1. Validation speed: a 5 s (100 frames at 20 fps) arm-waving stand on the default robot;
   "× real time" = simulated seconds (settle + clip + hold) / wall seconds of the playback,
   and clip seconds / wall seconds of the whole check (kinematic + dynamic + report). Target ≥ 30×.
2. Render fps at 640×480 (EGL/OSMesa, shadowsize 1024, no MSAA), frames incl. mj_forward. Target ≥ 20.
3. Feasibility: corpus clips by behaviour (standing, stepping, walking, turning, jumping, sitting)
   and the shared real HumanML3D clip, retargeted with and without ``balance=True``, then
   ``check_trajectory`` with default settings: fraction that pass. Targets (issue #6): every
   standing clip and ≥ 80 % of walking/turning clips pass with the balance-aware mode.  The
   balance mode may slow a stepping clip down (``summary["retime_factor"]``); the table shows the
   slow-down (median/max) and the retarget wall time per 100 input frames.
   Modes (``--modes``): ``plain`` (no balance), ``static`` (balance mode with the static gait
   only, the session-2 balance mode), ``balance`` (what ``parco run`` does: the dynamic gait, and
   the static gait once more where the dynamic plan fails the check,
   ``parco.pipeline.needs_static_fallback``; "1st check" counts the clips that pass without the
   fallback, "plans d/s" how many passing-or-final plans were dynamic / static).  "s/100 fr" is
   the retarget + check wall time per 100 input frames (both tries after a fallback).  ``--robustness``: the checks also run the perturbed reruns (friction ±30 %,
   servo gain ±20 %, +20 ms delay) and the table adds their pass rate.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL_CLIP = REPO.parent / "shared" / "data" / "humanml3d_sample" / "new_joints" / "012314.npy"
BEHAVIOURS = ("standing", "stepping", "walking", "turning", "jumping", "sitting")


def demo_trajectory(seconds: float = 5.0, fps: float = 20.0):
    """Standing on the default robot, waving the right arm (shoulder + elbow sines)."""
    from retarget.robots import default_robot
    from retarget.trajectory import JointTrajectory
    from sim.model import load_robot

    spec = default_robot()
    robot = load_robot(spec.xml_path)
    names = robot.actuator_joints
    t = np.arange(int(seconds * fps)) / fps
    q = np.zeros((t.size, len(names)))
    ramp = np.minimum(1.0, t)
    q[:, names.index("r_sho_pitch")] = 1.2 * ramp
    q[:, names.index("r_el")] = -0.8 * ramp * (1 + 0.5 * np.sin(2 * np.pi * t))
    z = robot.model.body_pos[robot.base_body][2]
    traj = JointTrajectory(robot=spec.name, model_hash=spec.model_hash(), joint_names=names, q=q,
                           base_pos=np.tile([0, 0, z], (t.size, 1)), base_quat=np.tile([1.0, 0, 0, 0], (t.size, 1)),
                           fps=fps, text="wave with the right arm")
    return traj, spec


def raw_step_rate(integrator: str = "implicitfast", steps: int = 3000) -> float:
    """mj_step calls per second of the default robot standing (the bound on playback speed)."""
    from retarget.robots import default_robot
    from sim.model import load_robot, mujoco

    robot = load_robot(default_robot().xml_path)
    m = robot.model
    m.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
    d = mujoco.MjData(m)
    d.qpos[robot.base_qposadr + 2] += 0.001
    mujoco.mj_forward(m, d)
    t0 = time.perf_counter()
    mujoco.mj_step(m, d, nstep=steps)
    return steps / (time.perf_counter() - t0)


def bench_speed(repeats: int = 3, integrator: str = "implicitfast") -> dict:
    from sim.api import run_check
    from sim.settings import CheckSettings

    traj, spec = demo_trajectory()
    settings = CheckSettings(integrator=integrator)
    run_check(traj, spec, settings=settings)                   # warm: model compile, imports
    rows = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_check(traj, spec, settings=settings)
        rows.append((time.perf_counter() - t0, res.report.summary))
    wall = statistics.median(r[0] for r in rows)
    rt = statistics.median(r[1]["realtime_factor"] for r in rows)
    bound = raw_step_rate(integrator) * settings.timestep_s
    return {"clip_s": traj.duration_s, "check_wall_s": wall, "clip_x_realtime": traj.duration_s / wall,
            "sim_x_realtime": rt, "mj_step_x_realtime": bound, "passed": res.report.passed}


def bench_render(frames: int = 60, shadows: bool = False) -> dict:
    from sim.api import run_check
    from sim.gl import RenderBackendError, require_offscreen_gl
    from sim.render import render_frames

    try:
        backend = require_offscreen_gl()
    except RenderBackendError as exc:
        return {"error": str(exc)}
    traj, spec = demo_trajectory()
    res = run_check(traj, spec)
    render_frames(traj, spec, result=res, width=640, height=480, max_frames=3)
    t0 = time.perf_counter()
    out = render_frames(traj, spec, result=res, width=640, height=480, max_frames=frames, shadows=shadows)
    return {"backend": backend, "frames": len(out), "fps": len(out) / (time.perf_counter() - t0)}


def behaviour_of(roots: list[str], legs: list[str]) -> str:
    if "jump" in roots:
        return "jumping"
    if "turn" in roots:
        return "turning"
    if {"walk_forward", "walk_backward"} & set(roots):
        return "walking"
    if "sit_down" in roots:
        return "sitting"
    if "side_step" in roots or legs:
        return "stepping"
    return "standing"


def corpus_clips(per: int, corpus: Path | None, max_bases: int = 400):
    """Yield (name, behaviour, joints (T, 22, 3)) with up to ``per`` clips per behaviour."""
    counts = {b: 0 for b in BEHAVIOURS}
    if corpus is not None:
        from parco.corpus.spec import LEG_ACTIONS, ROOT_ACTIONS

        for lab in sorted((corpus / "labels").glob("*.json")):
            info = json.loads(lab.read_text())
            acts = [a for seg in info.get("segments", []) for a in seg.get("actions", [])]
            roots = [r for r in ROOT_ACTIONS for a in acts if a == r or a.startswith(r + "_")]
            b = behaviour_of(roots, [a for a in acts if a in LEG_ACTIONS])
            if counts[b] < per:
                counts[b] += 1
                yield lab.stem, b, np.load(corpus / "new_joints" / f"{lab.stem}.npy")
        return
    from parco.corpus.build import CorpusConfig, make_base

    cfg = CorpusConfig()
    for base in range(max_bases):
        if all(c >= per for c in counts.values()):
            return
        clip = make_base(cfg, base, with_mirror=False)[0]
        segs = clip.spec.segments
        b = behaviour_of([s.root.name for s in segs], [s.leg.name for s in segs if s.leg is not None])
        if counts[b] < per:
            counts[b] += 1
            yield clip.name, b, clip.rendered.joints


MODES = {"plain": (False, "dynamic"), "static": (True, "static"), "balance": (True, "dynamic")}


def bench_feasibility(per: int, corpus: Path | None, log, modes=("plain", "balance"), robustness: bool = False) -> dict:
    from parco.pipeline import needs_static_fallback
    from retarget.api import retarget_motion
    from retarget.robots import default_robot
    from sim.api import check_trajectory
    from sim.settings import CheckSettings

    settings = CheckSettings(robustness=robustness)

    spec = default_robot()
    clips = list(corpus_clips(per, corpus))
    if REAL_CLIP.is_file():
        clips.append(("humanml3d_012314", "real clip", np.load(REAL_CLIP)))
    table: dict[str, dict[str, list[bool]]] = {}
    for name, beh, joints in clips:
        row = table.setdefault(beh, {m: [] for m in MODES})
        for mode in MODES:
            if mode not in modes:
                continue
            bal, gait = MODES[mode]
            t0 = time.perf_counter()
            slow, t_rt, plan, first, rate = 1.0, float("nan"), None, None, None
            try:
                traj, summ = retarget_motion(np.asarray(joints, float), spec, balance=bal, keep_going=True, fps=20.0,
                                             quality=False, gait=gait)
                rep = check_trajectory(traj, spec, settings=settings)
                first = rep.passed
                if mode == "balance" and needs_static_fallback(summ, rep):
                    traj, summ = retarget_motion(np.asarray(joints, float), spec, balance=True, keep_going=True,
                                                 fps=20.0, quality=False, gait="static")
                    rep = check_trajectory(traj, spec, settings=settings)
                t_rt = time.perf_counter() - t0
                slow = float(summ.get("retime_factor", 1.0))
                plan = summ.get("gait_plan")
                ok, why = rep.passed, rep.reason
                rate = rep.robustness["pass_rate"] if rep.robustness else None
            except Exception as exc:  # noqa: BLE001 - a benchmark row, not a crash
                ok, why = False, f"{type(exc).__name__}: {exc}"
            row[mode].append(ok)
            row.setdefault(f"{mode}_retime", []).append(slow)
            row.setdefault(f"{mode}_first", []).append(bool(first))
            row.setdefault(f"{mode}_plans", []).append(plan)
            if rate is not None:
                row.setdefault(f"{mode}_robust", []).append(rate)
            row.setdefault(f"{mode}_s_per_100", []).append(t_rt / max(len(joints), 1) * 100)
            log(f"  {name:>18} {beh:<10} {mode:<8} {'PASS' if ok else 'FAIL':<5} {str(plan):>7} gait, "
                f"retarget+check {t_rt:5.2f} s ({len(joints)} frames, retime x{slow:.2f})"
                f"{'' if rate is None else f', reruns {rate:.0%}'}  {'' if ok else why[:80]}")
    return table


def print_table(table: dict, modes) -> None:
    """One row per behaviour: pass counts, retime median/max and s/100 frames per mode, side by side."""
    cols = [m for m in MODES if m in modes]
    head = f"{'behaviour':<11} {'clips':>5}"
    for m in cols:
        head += f" | {m + ' pass':>12} {'retime med/max':>15}"
        if m == "balance":
            head += f" {'1st check':>12} {'plans d/s':>9}"
        head += f" {'reruns':>6} {'s/100 fr':>8}"
    print(head)
    for beh in [*BEHAVIOURS, "real clip"]:
        if beh not in table:
            continue
        row = table[beh]
        n = max(len(row[m]) for m in cols)
        line = f"{beh:<11} {n:>5}"
        for m in cols:
            r = row.get(f"{m}_retime", [])
            line += f" | {sum(row[m]):>9}/{n:<2}"
            line += f" {'x%.2f/x%.2f' % (np.median(r), max(r)) if r else '—':>15}"
            if m == "balance":
                plans = row.get(f"{m}_plans", [])
                line += f" {sum(row.get(f'{m}_first', [])):>9}/{n:<2}"
                line += f" {plans.count('dynamic'):>4}/{plans.count('static'):<4}"
            rb = row.get(f"{m}_robust")
            line += f" {'%5.0f%%' % (100 * np.mean(rb)) if rb else '—':>6}"
            line += f" {np.nanmean(row[f'{m}_s_per_100']):>8.2f}"
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-behaviour", type=int, default=2)
    ap.add_argument("--corpus", type=Path, default=None, help="a built corpus folder (default: generate in-process)")
    ap.add_argument("--skip-feasibility", action="store_true")
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--modes", default="plain,balance",
                    help="retarget modes to compare, side by side: plain, static (balance mode, static gait only), "
                         "balance (dynamic gait, static fallback: what parco run does)")
    ap.add_argument("--robustness", action="store_true", help="also run the perturbed reruns of every check")
    ap.add_argument("--skip-speed", action="store_true", help="no validation-speed rows")
    args = ap.parse_args()
    for integrator in () if args.skip_speed else ("implicitfast", "discrete"):
        sp = bench_speed(integrator=integrator)
        print(f"validation speed ({integrator}, dt 2 ms): {sp['clip_s']:.1f} s clip checked in "
              f"{sp['check_wall_s']:.3f} s = {sp['clip_x_realtime']:.0f}x real time (whole check); playback "
              f"{sp['sim_x_realtime']:.0f}x; bare mj_step {sp['mj_step_x_realtime']:.0f}x (target >= 30x); "
              f"{'passes' if sp['passed'] else 'FAILS'}")
    if not args.skip_render:
        for shadows in (False, True):
            r = bench_render(shadows=shadows)
            print(f"render 640x480{' with shadows' if shadows else ''}: {r['fps']:.1f} fps over {r['frames']} "
                  f"frames ({r['backend']}) (target >= 20)" if "fps" in r else f"render: unavailable ({r['error']})")
    if args.skip_feasibility:
        return
    print("feasibility (retarget -> check_trajectory, default settings):")
    modes = tuple(args.modes.split(","))
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        ap.error(f"unknown mode(s) {', '.join(unknown)}; expected {', '.join(MODES)}")
    table = bench_feasibility(args.per_behaviour, args.corpus, print, modes, robustness=args.robustness)
    print()
    print_table(table, modes)


if __name__ == "__main__":
    main()
