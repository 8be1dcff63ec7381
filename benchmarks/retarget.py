"""Benchmark: this project's CasADi/IPOPT IK vs mink on the same robot, targets and weights.

    python benchmarks/retarget.py [--clips 5] [--mink-iters 10] [--no-real] [--cpu] [--ablation]

Clips: procedural corpus clips (``parco.corpus``, when present), synthetic clips
(``retarget.synthetic``) and the shared real HumanML3D clip (``../shared/data``, when present).
Every solver gets the scaled keypoint targets of ``retarget.scaling`` with the config weights.
Three rows per clip:

* ``product`` -- the per-frame NLP as shipped: joint limits, servo speed bound, stance feet on the
  ground / flat / not sliding, swing feet above ground, feet apart, head orientation, smoothing.
  It solves a harder problem than mink, so its error is NOT comparable to mink's.
* ``same`` -- the same NLP with mink's task set only (keypoint positions, torso and foot
  orientation, posture; joint limits as bounds; no rows, no speed bound, no head or smoothing
  term): ``LoadedRobot.ik_constraints = False``.  This row and ``mink`` solve the same problem and
  are the like-for-like comparison.
* ``mink`` -- ``FrameTask`` position cost sqrt(w) per keypoint, torso/feet orientation cost
  sqrt(2 w) (our cost w |R - R*|_F^2 = 2 w theta^2 for a rotation error theta; mink's is
  c^2 theta^2), ``PostureTask`` sqrt(posture_weight), ``ConfigurationLimit``; up to
  ``--mink-iters`` QP iterations per frame, daqp, stopping when the keypoint error improves by
  < 1e-4 m (GMR style).

frames/s excludes the one-time NLP build and compilation (printed separately); ``--cpu`` times
with the process CPU clock instead of the wall clock (fairer on a shared, loaded machine).
Keypoint error is measured by MuJoCo FK against the targets.  ``--ablation`` adds the error and
speed of the product NLP with one feature switched off at a time (where its error comes from).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PARCO_IK_JIT", "wait")   # time the compiled IK, not a run racing its compile

from retarget.api import solve_frames  # noqa: E402
from retarget.robot_model import load_robot  # noqa: E402
from retarget.robots import default_robot  # noqa: E402
from retarget.scaling import scale_motion  # noqa: E402
from retarget.synthetic import synthetic_clip  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "humanml3d_sample" / "new_joints" / "012314.npy"


def clips(n_corpus: int, real: bool) -> list[tuple[str, np.ndarray]]:
    out = []
    try:
        from parco.corpus.render import render
        from parco.corpus.spec import sample_clip

        rng = np.random.default_rng(0)
        out += [(f"corpus{i}", render(sample_clip(rng)).joints) for i in range(n_corpus)]
    except ImportError:
        print("(parco.corpus not available: synthetic clips only)")
    out += [(f"synth_{k}", synthetic_clip(k, 5.0, seed=1)) for k in ("walk", "wave", "squat")]
    if real and REAL.is_file():
        out.append(("real_012314", np.load(REAL)))
    return out


def keypoint_error_mm(rob, q, base_pos, base_quat, targets) -> np.ndarray:
    import mujoco

    m = rob.model
    d = mujoco.MjData(m)
    err = []
    for t in range(len(q)):
        d.qpos[:3], d.qpos[3:7] = base_pos[t], base_quat[t]
        d.qpos[rob.joint_qpos] = q[t]
        mujoco.mj_kinematics(m, d)
        p = np.array([d.xpos[b] + d.xmat[b].reshape(3, 3) @ off for b, off in rob.keypoints])
        err.append(np.linalg.norm(p - targets[t], axis=1))
    return np.array(err).ravel() * 1000


class MinkIK:
    """mink set up with the same targets and weights as the project's IK."""

    def __init__(self, rob, iters: int):
        import mink

        self.mink, self.rob, self.iters = mink, rob, iters
        m = rob.model
        cfg = rob.cfg
        self.conf = mink.Configuration(m)
        self.tasks = []
        for kp, (body, off) in zip(cfg.keypoints, rob.keypoints):
            kind, name = kp.target
            self.tasks.append(mink.FrameTask(name, kind, position_cost=np.sqrt(kp.weight), orientation_cost=0.0))
        self.kp_tasks = list(self.tasks)
        # ours: w |R - R*|_F^2 = 4 w (1 - cos theta) ~ 2 w theta^2; mink: c^2 |log(R*^T R)|^2 = c^2 theta^2
        self.torso = mink.FrameTask(cfg.torso_body, "body", position_cost=0.0,
                                    orientation_cost=np.sqrt(2 * cfg.torso_weight))
        self.feet = [mink.FrameTask(b, "body", position_cost=0.0, orientation_cost=np.sqrt(2 * cfg.foot.weight))
                     for b in (cfg.foot.left_body, cfg.foot.right_body)]
        posture = mink.PostureTask(m, cost=np.sqrt(max(cfg.posture_weight, 1e-6)))
        posture.set_target(m.qpos0)
        self.tasks += [self.torso, *self.feet, posture]
        self.limits = [mink.ConfigurationLimit(m)]

    def solve(self, tg, dt: float):
        mink = self.mink
        T = tg.pos.shape[0]
        q = np.array(self.rob.model.qpos0)
        root_k = tg.names.index(self.rob.cfg.root_keypoint)
        q[:3] = tg.pos[0, root_k] - (self.rob.rest.pos[root_k] - q[:3])
        self.conf.update(q)
        out = np.zeros((T, self.rob.model.nq))
        iters = 0
        for t in range(T):
            for task, p in zip(self.kp_tasks, tg.pos[t]):
                task.set_target(mink.SE3.from_translation(p))
            self.torso.set_target(mink.SE3.from_rotation(mink.SO3.from_matrix(tg.torso_rot[t])))
            for s in range(2):
                self.feet[s].set_target(mink.SE3.from_rotation(mink.SO3.from_matrix(tg.foot_rot[t, s])))
            prev = np.inf
            for _ in range(self.iters):
                v = mink.solve_ik(self.conf, self.tasks, dt, "daqp", damping=1e-3, limits=self.limits)
                self.conf.integrate_inplace(v, dt)
                iters += 1
                e = sum(np.linalg.norm(task.compute_error(self.conf)) for task in self.kp_tasks)
                if prev - e < 1e-4:
                    break
                prev = e
            out[t] = self.conf.q
        return out, iters / T


def same_problem(rob):
    """``rob`` with mink's task set only: no rows, no speed bound, no head or smoothing term."""
    cfg = dataclasses.replace(rob.cfg, max_speed_rad_s=1e6, head_weight=0.0, smooth_weight=0.0)
    return dataclasses.replace(rob, cfg=cfg, ik_constraints=False)


def ablations(rob) -> list[tuple[str, object, bool]]:
    """(label, robot, keep contacts) for the product NLP with one feature off at a time."""
    c = rob.cfg
    return [("product", rob, True),
            ("-contacts", rob, False),
            ("-speed bound", dataclasses.replace(rob, cfg=dataclasses.replace(c, max_speed_rad_s=1e6)), True),
            ("-head, -smoothing", dataclasses.replace(rob, cfg=dataclasses.replace(c, head_weight=0.0,
                                                                                    smooth_weight=0.0)), True),
            ("-all rows", dataclasses.replace(rob, ik_constraints=False), False),
            ("same (mink's set)", same_problem(rob), False)]


def run_ours(rob, tg, contacts: bool, clock, out: dict | None = None) -> tuple[float, np.ndarray, float]:
    if not contacts:
        tg = dataclasses.replace(tg, contact=np.zeros_like(tg.contact))
    t0 = clock()
    res = solve_frames(rob, tg, 20.0, keep_going=True)
    dt = clock() - t0
    if out is not None:
        out.update(res)
    return dt, keypoint_error_mm(rob, res["q"], res["base_pos"], res["base_quat"], tg.pos), float(np.mean(res["iters"]))


def shared_objective(rob, tg, base_pos, base_quat, q) -> np.ndarray:
    """Per frame, the objective both 'same' and mink minimise (the NLP's cost with mink's task set)."""
    from retarget.solver import _quat_mat, features

    fn, cfg = features(rob).fn, rob.cfg
    w = np.array([k.weight for k in cfg.keypoints])
    f = np.zeros(len(q))
    for t in range(len(q)):
        kp, torso, feet = fn(np.r_[base_pos[t], np.zeros(3), q[t]], _quat_mat(base_quat[t]).reshape(-1))[:3]
        kp, torso, feet = np.asarray(kp), np.asarray(torso).ravel(), np.asarray(feet)
        f[t] = (np.sum(w * np.sum((kp - tg.pos[t]) ** 2, axis=1)) + cfg.posture_weight * np.sum(q[t] ** 2)
                + cfg.torso_weight * np.sum((torso - tg.torso_rot[t].reshape(-1)) ** 2)
                + cfg.foot.weight * np.sum((feet - tg.foot_rot[t].reshape(2, 9)) ** 2))
    return f


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=5, help="number of corpus clips")
    ap.add_argument("--mink-iters", type=int, default=10)
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--cpu", action="store_true", help="time with the process CPU clock (loaded machine)")
    ap.add_argument("--ablation", action="store_true", help="also: product NLP with one feature off at a time")
    args = ap.parse_args()
    from retarget.solver import JIT_STATUS, frame_solver

    clock = time.process_time if args.cpu else time.perf_counter
    rob = load_robot(default_robot())
    same = same_problem(rob)
    t0 = time.perf_counter()
    frame_solver(rob)
    frame_solver(same)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mk = MinkIK(rob, args.mink_iters)
    mink_setup_s = time.perf_counter() - t0
    print(f"robot {rob.name}: {rob.n} joints, {len(rob.keypoints)} keypoints; NLP build {build_s:.2f} s (once; "
          f"compiled functions: {', '.join(f'{k} {v}' for k, v in JIT_STATUS.items() if not k.endswith(('_warm', '_cold')))}), "
          f"mink setup {mink_setup_s:.2f} s; clock: {'process CPU' if args.cpu else 'wall'}")
    hdr = f"{'clip':<13}{'frames':>7} | {'product':>8}{'med mm':>7}{'p95 mm':>7}{'it':>4} | " \
          f"{'same':>6}{'med mm':>7}{'p95 mm':>7}{'it':>4} | {'mink':>6}{'med mm':>7}{'p95 mm':>7}{'it':>4} | " \
          f"{'same/mink':>9}{'prod/mink':>10}"
    print("frames/s per solver; 'same' and 'mink' solve the same problem (comparable); 'product' adds the "
          "feet/ground rows, speed bound, head and smoothing terms (not comparable)")
    print(hdr)
    print("-" * len(hdr))
    keys = ("prod", "same", "mink")
    tot = {k: [0.0, [], []] for k in keys}
    F = 0
    objective: list[tuple[np.ndarray, np.ndarray]] = []
    all_clips = clips(args.clips, not args.no_real)
    for name, joints in all_clips:
        tg = scale_motion(joints, 20.0, rob.cfg, rob.rest)
        T = len(joints)
        res_same: dict = {}
        row = {"prod": run_ours(rob, tg, True, clock), "same": run_ours(same, tg, False, clock, res_same)}
        t0 = clock()
        qm, it_m = mk.solve(tg, 1.0 / 20.0)
        row["mink"] = (clock() - t0, keypoint_error_mm(rob, qm[:, 7:], qm[:, :3], qm[:, 3:7], tg.pos), it_m)
        f_same = shared_objective(rob, tg, res_same["base_pos"], res_same["base_quat"], res_same["q"])
        f_mink = shared_objective(rob, tg, qm[:, :3], qm[:, 3:7], qm[:, 7:])
        objective.append((f_same, f_mink))
        cells = []
        for k in keys:
            dt, e, it = row[k]
            w = 8 if k == "prod" else 6
            cells.append(f"{T / dt:>{w}.0f}{np.median(e):>7.2f}{np.percentile(e, 95):>7.2f}{it:>4.1f}")
            tot[k][0] += dt
            tot[k][1].append(e)
            tot[k][2].append(np.full(T, it))
        F += T
        print(f"{name:<13}{T:>7} | " + " | ".join(cells) +
              f" | {row['mink'][0] / row['same'][0]:>8.2f}x{row['mink'][0] / row['prod'][0]:>9.2f}x")
    print("-" * len(hdr))
    cells = []
    for k in keys:
        dt, e, it = tot[k][0], np.concatenate(tot[k][1]), np.concatenate(tot[k][2])
        w = 8 if k == "prod" else 6
        cells.append(f"{F / dt:>{w}.0f}{np.median(e):>7.2f}{np.percentile(e, 95):>7.2f}{it.mean():>4.1f}")
    print(f"{'all':<13}{F:>7} | " + " | ".join(cells) +
          f" | {tot['mink'][0] / tot['same'][0]:>8.2f}x{tot['mink'][0] / tot['prod'][0]:>9.2f}x")
    fs_, fm_ = (np.concatenate([o[i] for o in objective]) for i in (0, 1))
    print(f"shared objective (same vs mink): 'same' lower on {100 * np.mean(fs_ <= fm_ * (1 + 1e-9)):.0f}% of frames, "
          f"mean {fs_.mean():.4e} vs {fm_.mean():.4e}")
    print(f"targets: 'same' >= 1.5x mink frames/s at no worse median and p95 error; >= 400 frames/s "
          f"(20x real time at 20 fps); product incl. build: {F / (tot['prod'][0] + build_s):.0f} frames/s")
    if args.ablation:
        print("\nablation (all clips): where the product NLP's keypoint error comes from")
        for label, r, contacts in ablations(rob):
            frame_solver(r)
            dt, es, its = 0.0, [], []
            for name, joints in all_clips:
                tg = scale_motion(joints, 20.0, rob.cfg, rob.rest)
                d, e, it = run_ours(r, tg, contacts, clock)
                dt, es, its = dt + d, es + [e], its + [it]
            e = np.concatenate(es)
            print(f"  {label:<20} {F / dt:>6.0f} frames/s  median {np.median(e):5.2f} mm  "
                  f"p95 {np.percentile(e, 95):6.2f} mm  iterations {np.mean(its):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
