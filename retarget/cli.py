"""``parco retarget``: HumanMotion .npz (or a (T, 22, 3) .npy of joints) -> JointTrajectory .npz."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from retarget.errors import RetargetError


def build_parser(prog: str = "parco retarget") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Retarget SMPL-22 human motion onto an MJCF humanoid "
                                "(CasADi/IPOPT IK with joint limits, servo speed bounds and foot contacts).")
    p.add_argument("motion", help="HumanMotion .npz, or .npy of (T, 22, 3) joint positions [m], y up, 20 fps")
    p.add_argument("-o", "--output", required=True, help="JointTrajectory .npz to write")
    p.add_argument("--robot", default="default", help="'default' (parco_op3) or the path of an MJCF file")
    p.add_argument("--config", default=None, help="retarget config TOML (default: retarget.toml beside the MJCF)")
    p.add_argument("--balance", action="store_true",
                   help="windowed re-solve keeping COM and cart-table ZMP inside the support polygon")
    p.add_argument("--gait", choices=("dynamic", "static"), default="dynamic",
                   help="with --balance, a clip with steps: 'dynamic' (ZMP preview, the human's pace; default) or "
                        "'static' (COM over the stance foot, slowed up to x3.5; parco run's fallback)")
    p.add_argument("--smooth", action="store_true", help="windowed re-solve with an acceleration penalty")
    p.add_argument("--keep-going", action="store_true",
                   help="flag failed / unreachable / NaN frames in the status array instead of stopping")
    p.add_argument("--fps", type=float, default=20.0, help="frame rate of a .npy input [Hz]")
    p.add_argument("--report", default=None, metavar="DIR", help="write quality.json and PNG plots here")
    return p


def _load_motion(path: Path, fps: float):
    from parco.motion import HumanMotion

    if not path.is_file():
        raise RetargetError(f"{path}: motion file not found")
    if path.suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise RetargetError(f"{path}: not a plain .npy array ({exc})") from None
    return HumanMotion.load(path)


def main(args: argparse.Namespace) -> int:
    from retarget.api import retarget_motion
    from retarget.robots import resolve_robot

    spec = resolve_robot(args.robot, args.config)
    motion = _load_motion(Path(args.motion), args.fps)
    traj, summary = retarget_motion(motion, spec, balance=args.balance, smooth=args.smooth,
                                    keep_going=args.keep_going, fps=args.fps, gait=args.gait)
    traj.save(args.output)
    if args.report:
        from retarget.quality import write_report
        from retarget.robot_model import load_robot
        from retarget.scaling import scale_motion

        rob = load_robot(spec)
        joints = motion.joints if hasattr(motion, "joints") else np.nan_to_num(np.asarray(motion, float))
        contact = scale_motion(joints, traj.fps, rob.cfg, rob.rest).contact
        write_report(args.report, traj, rob, summary, contact=contact)
    q = summary.get("quality", {})
    print(f"retargeted {summary['frames']} frames onto {summary['robot']} in {summary['seconds']['total']:.2f} s "
          f"({summary['mode']}{', ' + summary['gait_plan'] + ' gait' if summary.get('gait_plan') else ''}, "
          f"retime x{summary['retime_factor']:.2f}); keypoint error median {q.get('keypoint_error_mm', {}).get('median', float('nan'))} mm")
    print(q.get("verdict", ""))
    if args.report:
        print(f"report: {Path(args.report) / 'quality.json'}")
    return 0
