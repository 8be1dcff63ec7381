"""``parco motion``: build and inspect ``HumanMotion`` files.

    parco motion import JOINTS_OR_VECS.npy -o motion.npz [--text TEXT] [--fps 20]
    parco motion info motion.npz
    parco motion clean motion.npz -o clean.npz [--robot default|PATH.xml] [--json report.json]

``import`` detects the input by shape: (T, 22, 3) HumanML3D joints [m], (T, 21, 3) KIT-ML
joints [mm], (T, 263) HumanML3D features or (T, 251) KIT-ML features (raw, not
normalised; decoded with ``parco.features.decode`` and kept in ``features``). KIT-ML
millimetres are converted to metres so every ``HumanMotion`` is in metres.

``clean`` is the foot-contact cleanup stage of ``parco run`` on its own (``parco.cleanup``, with the
stance thresholds of the robot's retarget config): stance feet planted, legs repaired by two-bone IK.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from parco.features import FEATURE_DIM, decode
from parco.features_cli import ArrayFileError, check_finite, load_array
from parco.motion import HumanMotion
from parco.skeleton import DATASET_SKELETON, skeleton_for

# Raw KIT-ML positions are in millimetres; HumanMotion is in metres.
DATASET_TO_METRES = {"humanml3d": 1.0, "kit": 1e-3}


def detect(arr: np.ndarray, path) -> tuple[str, str]:
    """(dataset, kind) of an array: kind is ``"joints"`` or ``"features"``."""
    for dataset in DATASET_SKELETON:
        n_j = skeleton_for(dataset).n_joints
        if arr.ndim == 3 and arr.shape[1:] == (n_j, 3):
            return dataset, "joints"
        if arr.ndim == 2 and arr.shape[1] == FEATURE_DIM[dataset]:
            return dataset, "features"
    raise ArrayFileError(path, f"has shape {arr.shape}; expected joints (T, 22, 3) / (T, 21, 3) or features "
                               f"(T, 263) / (T, 251)")


def import_motion(path, *, text: str = "", fps: float | None = None) -> HumanMotion:
    """Build a ``HumanMotion`` from a joints or features ``.npy`` (see the module docstring)."""
    arr = load_array(path, "joints (T, J, 3) or features (T, D)")
    dataset, kind = detect(arr, path)
    if len(arr) < 1:
        raise ArrayFileError(path, "has zero frames")
    check_finite(path, arr, kind)
    sk = skeleton_for(dataset)
    features = None
    if kind == "features":
        features = arr.astype(np.float32)
        joints = decode(arr, dataset)
    else:
        joints = arr.astype(np.float64)
    joints = joints * DATASET_TO_METRES[dataset]
    return HumanMotion(joints=joints, fps=sk.fps if fps is None else fps, skeleton=sk.name, text=text,
                       features=features, source=f"import {kind} {Path(path).name}")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="action", required=True)
    imp = sub.add_parser("import", help="joints or features .npy -> HumanMotion .npz")
    imp.add_argument("input", help="(T, 22|21, 3) joints or (T, 263|251) features .npy")
    imp.add_argument("-o", "--output", required=True, help="output HumanMotion .npz (written atomically)")
    imp.add_argument("--text", default="", help="caption or prompt stored with the motion")
    imp.add_argument("--fps", type=float, default=None, help="frame rate [Hz] (default: the dataset's, 20 / 12.5)")
    info = sub.add_parser("info", help="print a HumanMotion's frames, fps, skeleton and text")
    info.add_argument("motion", help="HumanMotion .npz")
    clean = sub.add_parser("clean", help="plant the stance feet (the cleanup stage of parco run)")
    clean.add_argument("motion", help="HumanMotion .npz (SMPL-22)")
    clean.add_argument("-o", "--output", required=True, help="cleaned HumanMotion .npz (written atomically)")
    clean.add_argument("--robot", default="default",
                       help="robot whose retarget config gives the stance thresholds: default or PATH.xml")
    clean.add_argument("--json", default=None, metavar="PATH", help="also write the cleanup report as JSON")
    return parser


def main(args) -> int:
    if args.action == "import":
        if args.fps is not None and not (np.isfinite(args.fps) and args.fps > 0):
            raise ArrayFileError(args.input, f"--fps is {args.fps}, expected a positive number")
        motion = import_motion(args.input, text=args.text, fps=args.fps)
        motion.save(args.output)
        print(f"wrote {args.output}: {motion.n_frames} frames at {motion.fps:g} fps on {motion.skeleton}"
              + (" (with features)" if motion.features is not None else ""))
        return 0
    if args.action == "clean":
        from parco.contract import save_json
        from parco.pipeline import cleanup

        cleaned, report = cleanup(HumanMotion.load(args.motion), args.robot)
        cleaned.save(args.output)
        if args.json:
            save_json(args.json, report.to_dict())
        print(f"wrote {args.output}: {report.summary()}")
        return 0
    m = HumanMotion.load(args.motion)
    height = m.joints[..., 1].max() - m.joints[..., 1].min()
    print(f"{args.motion}: {m.n_frames} frames, {m.fps:g} fps, {m.duration_s:.2f} s, skeleton {m.skeleton}, "
          f"height range {height:.2f} m, features {None if m.features is None else m.features.shape}, "
          f"text {m.text!r}, source {m.source!r}")
    return 0
