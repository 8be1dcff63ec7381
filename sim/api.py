"""Stage API: ``check_trajectory(traj, robot) -> BalanceReport`` (kinematic + dynamic balance check).

``robot`` is anything with an ``.xml_path`` (``retarget.robots.RobotSpec``) or a path to an MJCF.
The kinematic check judges the planned pose (``traj.q_planned`` when stored, else ``q``;
``summary["kinematic_pose"]`` says which); the playback commands ``q``, the servo targets.
The verdict passes only when no failure is found: the kinematic ZMP leaves the support
polygon for longer than ``zmp_violation_max_s`` (when ``kinematic_fails``), the open-loop
playback falls (tilt, COM height, non-foot contact), the contact CoP sits on the support
edge, a joint loses track, the simulation diverges, or (with ``robustness`` on) the rerun
pass rate is below ``robustness_min_pass_rate``.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.balance import KinematicSeries, first_sustained, kinematic_series
from sim.dynamics import Playback, ground_offset, robustness_runs, simulate
from sim.errors import SimError
from sim.model import Binding, bind_trajectory, load_robot, mujoco
from sim.report import BalanceReport, Failure
from sim.settings import CheckSettings


@dataclass(frozen=True)
class CheckResult:
    """Everything one check computed; ``report`` is what gets saved, the rest feeds rendering."""

    report: BalanceReport
    binding: Binding
    kinematic: KinematicSeries
    playback: Playback
    reruns: tuple[Playback, ...] = ()


def xml_path_of(robot) -> Path:
    """The MJCF path of a RobotSpec-like object (``.xml_path``) or of a path."""
    path = getattr(robot, "xml_path", robot)
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"robot must have .xml_path or be a path, got {type(robot).__name__}")
    return Path(path)


def _r(x) -> list:
    return np.round(np.asarray(x, float), 5).tolist()


def kinematic_failure(ks: KinematicSeries, settings: CheckSettings) -> Failure | None:
    """First sustained ZMP support-margin violation of the reference, or None."""
    with np.errstate(invalid="ignore"):
        mask = ks.margin < settings.zmp_margin_min_m
    i = first_sustained(mask, ks.time_s, settings.zmp_violation_max_s)
    if i is None:
        return None
    j = i
    while j < len(mask) and mask[j]:
        j += 1
    worst = float(np.nanmin(ks.margin[i:j]))                      # over this violation run
    where = "outside" if worst < 0 else "too close to the edge of"
    dt = float(ks.time_s[1] - ks.time_s[0]) if len(ks.time_s) > 1 else 0.0
    return Failure("zmp_outside_support", float(ks.time_s[i]),
                   f"reference ZMP up to {abs(worst) * 1e3:.0f} mm {where} the support polygon for "
                   f"{(j - i) * dt:.2f} s (needs >= {settings.zmp_margin_min_m * 1e3:g} mm inside)")


def _zmp_vs_cop(binding: Binding, pb: Playback, settings: CheckSettings, until_s: float) -> tuple[np.ndarray, float]:
    """Formula ZMP of the simulated states (N, 2) and its RMS distance [m] to the contact CoP."""
    if len(pb.time_s) < 3:
        return np.full((len(pb.time_s), 2), np.nan), float("nan")
    ks = kinematic_series(binding.robot, pb.qpos, 1.0 / settings.analysis_hz, qvel=pb.qvel,
                          contact_tol_m=settings.contact_tol_m, smooth_window=3, t0=float(pb.time_s[0]),
                          with_support=False)
    ok = np.isfinite(pb.cop).all(axis=1) & (pb.time_s <= until_s)
    ok[:2] = ok[-2:] = False                      # one-sided differences at the ends
    err = np.linalg.norm(ks.zmp - pb.cop, axis=1)[ok]
    return ks.zmp, float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan")


def kinematic_binding(binding: Binding, traj) -> Binding:
    """The pose the kinematic check judges: the plan (``traj.q_planned``) when the trajectory stores
    one, else ``binding`` itself. ``q`` then holds the commanded servo targets (plan + the servo
    feed-forward that the servos' lag and sag take back out), which the dynamic playback commands."""
    q_planned = getattr(traj, "q_planned", None)
    if q_planned is None:
        return binding
    q_planned = np.asarray(q_planned, float)
    if q_planned.shape != (binding.qpos.shape[0], len(binding.joint_qposadr)) or not np.isfinite(q_planned).all():
        raise SimError(f"trajectory q_planned has shape {q_planned.shape} or NaN/inf; expected finite "
                       f"({binding.qpos.shape[0]}, {len(binding.joint_qposadr)}) like q")
    qpos = binding.qpos.copy()
    qpos[:, binding.joint_qposadr] = q_planned
    return dataclasses.replace(binding, qpos=qpos)


def run_check(traj, robot, *, settings: CheckSettings | None = None) -> CheckResult:
    """Kinematic check, dynamic playback (and robustness reruns); returns the report and the series."""
    settings = settings or CheckSettings()
    start = time.perf_counter()
    path = xml_path_of(robot)
    binding = bind_trajectory(traj, load_robot(path), check_hash=settings.check_model_hash)
    planned = kinematic_binding(binding, traj)
    b = binding.robot.base_qposadr
    shifted = planned.qpos.copy()
    shifted[:, b + 2] += ground_offset(planned, settings.ground_clearance_m)
    ks = kinematic_series(binding.robot, shifted, 1.0 / binding.fps, contact_tol_m=settings.contact_tol_m)
    kin_fail = kinematic_failure(ks, settings)
    pb = simulate(binding, settings, ks.com[:, 2])
    reruns: tuple[Playback, ...] = ()
    failures = list(pb.failures)
    if kin_fail is not None and settings.kinematic_fails:
        failures.append(kin_fail)
    robustness = None
    if settings.robustness:
        reruns = tuple(robustness_runs(lambda: bind_trajectory(traj, load_robot(path), check_hash=False),
                                       settings, ks.com[:, 2]))
        rate = sum(r.passed for r in reruns) / len(reruns)
        robustness = {"pass_rate": rate, "min_pass_rate": settings.robustness_min_pass_rate,
                      "runs": [{"name": r.variant.name, "passed": r.passed,
                                "reason": r.failures[0].line() if r.failures else "ok",
                                "failure_time_s": r.failures[0].time_s if r.failures else None} for r in reruns]}
        if rate < settings.robustness_min_pass_rate:
            at = min(r.failures[0].time_s for r in reruns if r.failures)    # earliest failure of a rerun
            failures.append(Failure("robustness", at, f"only {rate:.0%} of perturbed reruns pass "
                                                      f"(needs {settings.robustness_min_pass_rate:.0%})"))
    failures.sort(key=lambda f: f.time_s)
    first = failures[0] if failures else None
    until = first.time_s if first else float("inf")
    zmp_sim, zmp_cop_rms = _zmp_vs_cop(binding, pb, settings, until)
    wall = time.perf_counter() - start
    err = np.abs(pb.joint_error)
    lo, hi = binding.robot.model.actuator_ctrlrange.T
    limited = binding.robot.model.actuator_ctrllimited.astype(bool)
    outside = limited & ((binding.targets() < lo - 1e-3) | (binding.targets() > hi + 1e-3))   # (T, nu)
    speed = np.abs(np.gradient(binding.targets(), 1.0 / binding.fps, axis=0)) if traj.n_frames > 1 \
        else np.zeros((1, binding.robot.model.nu))                                          # (T, nu) rad/s
    summary = {
        "kinematic_pose": "commanded" if planned is binding else "planned",   # pose of the COM/ZMP check
        "kin_min_zmp_margin_m": float(np.nanmin(ks.margin)) if np.isfinite(ks.margin).any() else None,
        "kin_min_zmp_cart_margin_m": float(np.nanmin(ks.margin_cart)) if np.isfinite(ks.margin_cart).any() else None,
        "kin_min_com_margin_m": float(np.nanmin(ks.com_margin)) if np.isfinite(ks.com_margin).any() else None,
        "kin_flight_frames": int((~ks.feet_down.any(axis=1)).sum()),
        "kin_max_penetration_m": float(max(0.0, -np.nanmin(ks.sole_min_z))),
        "kin_max_stance_foot_speed_mps": float(ks.stance_foot_speed().max(initial=0.0)),
        "targets_outside_ctrlrange_frames": int(outside.any(axis=1).sum()),
        "targets_outside_ctrlrange_joints": [binding.robot.actuator_joints[i] for i in np.flatnonzero(outside.any(0))],
        "solver_failed_frames": int((np.asarray(traj.status) >= 2).sum()),
        "kin_max_joint_speed_rad_s": float(speed.max()),
        "kin_fastest_joint": binding.robot.actuator_joints[int(np.argmax(speed.max(axis=0)))],
        "kin_zmp_violation": kin_fail.line() if kin_fail else None,
        "dyn_min_cop_margin_m": float(np.nanmin(pb.cop_margin)) if np.isfinite(pb.cop_margin).any() else None,
        "dyn_max_tilt_deg": float(pb.tilt_deg.max()), "dyn_max_tilt_error_deg": float(pb.tilt_error_deg.max()),
        "dyn_min_com_ratio": float(pb.com_ratio.min()),
        "joint_error_rms_rad": float(np.sqrt(np.mean(err ** 2))), "joint_error_max_rad": float(err.max()),
        "base_pos_error_max_m": float(np.linalg.norm(pb.base_pos_error, axis=1).max()),
        "actuator_saturation_max_frac": float(pb.saturation.max()),
        "actuators_force_limited": bool(binding.robot.model.actuator_forcelimited.all()),
        "zmp_vs_cop_rms_m": zmp_cop_rms, "z_offset_m": pb.z_offset_m,
        "sim_seconds": pb.sim_s, "sim_wall_s": pb.wall_s, "realtime_factor": pb.sim_s / max(pb.wall_s, 1e-9),
        "check_wall_s": wall,
    }
    report = BalanceReport(
        passed=first is None, reason=first.line() if first else "ok",
        failure_kind=first.kind if first else None, failure_time_s=first.time_s if first else None,
        failures=tuple(failures), robot=traj.robot, model_hash=binding.robot.model_hash,
        trajectory_hash=traj.content_hash(), n_frames=traj.n_frames, fps=traj.fps,
        settings=settings.to_dict(), summary=summary,
        kinematic={"time_s": _r(ks.time_s), "com": _r(ks.com), "zmp": _r(ks.zmp), "zmp_cart": _r(ks.zmp_cart),
                   "margin": _r(ks.margin), "margin_cart": _r(ks.margin_cart), "com_margin": _r(ks.com_margin),
                   "feet_down": ks.feet_down.sum(axis=1).tolist()},
        dynamic={"time_s": _r(pb.time_s), "com": _r(pb.com), "cop": _r(pb.cop), "cop_margin": _r(pb.cop_margin),
                 "zmp": _r(zmp_sim), "com_ratio": _r(pb.com_ratio), "tilt_deg": _r(pb.tilt_deg),
                 "tilt_error_deg": _r(pb.tilt_error_deg), "joint_error_max": _r(err.max(axis=1)),
                 "base_pos_error": _r(np.linalg.norm(pb.base_pos_error, axis=1))},
        tracking={"joints": {j: {"rms": float(np.sqrt(np.mean(err[:, i] ** 2))), "max": float(err[:, i].max()),
                                 "saturated_frac": float(pb.saturation[i])}
                             for i, j in enumerate(binding.robot.actuator_joints)},
                  "base_pos_rms_m": float(np.sqrt(np.mean(np.sum(pb.base_pos_error ** 2, axis=1)))),
                  "base_pos_final_m": _r(pb.base_pos_error[-1])},
        warnings=pb.warnings, robustness=robustness, mujoco_version=mujoco.__version__)
    return CheckResult(report=report, binding=binding, kinematic=ks, playback=pb, reruns=reruns)


def check_trajectory(traj, robot, *, settings: CheckSettings | None = None) -> BalanceReport:
    """Validate ``traj`` on ``robot`` (``.xml_path``) and return the ``BalanceReport``."""
    return run_check(traj, robot, settings=settings).report
