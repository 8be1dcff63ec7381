"""A robot prepared for retargeting: compiled MJCF + validated config + the numbers the IK needs.

``load_robot(spec)`` compiles the MJCF once per (file hash, config file) and caches the result, so
repeated ``retarget_motion`` calls in one process pay the model and NLP build once.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retarget import kinematics as kin
from retarget.config import RetargetConfig, load_config, require_name, validate_against_model
from retarget.errors import RetargetError
from retarget.scaling import RobotRest, robot_rest


class RobotModelError(RetargetError):
    """The MJCF cannot serve as a retarget target (does not compile, no free base, ball joints...)."""


@dataclass(frozen=True, eq=False)
class LoadedRobot:
    """Compiled robot and the derived retarget data (ids index the MjModel arrays)."""

    name: str
    xml_path: Path
    model_hash: str
    model: object                        # mujoco.MjModel (read-only use)
    cfg: RetargetConfig
    tree: kin.KinematicTree
    joint_names: tuple[str, ...]         # actuated hinge/slide joints, qpos order
    joint_qpos: np.ndarray               # (n,) qpos address of each
    lower: np.ndarray                    # (n,) joint range [rad]
    upper: np.ndarray
    keypoints: tuple[tuple[int, np.ndarray], ...]   # (body id, local offset) per config keypoint
    torso_body: int
    head_body: int | None
    foot_bodies: tuple[int, int]         # left, right
    soles: tuple[tuple[int, np.ndarray], tuple[int, np.ndarray]]
    foot_corners: tuple[np.ndarray, np.ndarray]    # (4, 3) bottom corners in the foot body frame
    foot_half: tuple[float, float]       # support rectangle half-length (x), half-width (y) [m]
    sole_offset: tuple[np.ndarray, np.ndarray]     # sole site in the foot body frame
    rest: RobotRest
    mass: float
    ik_constraints: bool = True          # False: per-frame NLP with costs and variable bounds only (no ground,
                                         # stance or separation rows) -- the benchmark's like-for-like mink row

    @property
    def n(self) -> int:
        return len(self.joint_names)


def _point(m, kind: str, name: str, where: str) -> tuple[int, np.ndarray]:
    i = require_name(m, kind, name, where)
    if kind == "site":
        return int(m.site_bodyid[i]), np.array(m.site_pos[i], dtype=np.float64)
    return i, np.zeros(3)


@functools.lru_cache(maxsize=8)
def _load(xml_path: str, model_hash: str, config_path: str, config_mtime: float) -> LoadedRobot:
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_path(xml_path)
    except ValueError as exc:
        raise RobotModelError(f"{xml_path}: MJCF does not compile: {exc}") from None
    cfg = load_config(config_path)
    validate_against_model(cfg, m)
    if m.njnt == 0 or m.jnt_type[0] != kin.FREE:
        raise RobotModelError(f"{xml_path}: the first joint must be a free joint (floating base); "
                              f"a humanoid target needs one")
    other = [j for j in range(1, m.njnt)]
    bad = [m.joint(j).name for j in other if m.jnt_type[j] not in (kin.HINGE, kin.SLIDE)]
    if bad:
        raise RobotModelError(f"{xml_path}: joints {bad} are ball/free joints; the retargeter drives "
                              f"hinge and slide joints only (ball joints are supported by FK only)")
    names = tuple(m.joint(j).name for j in other)
    lower = np.array([m.jnt_range[j, 0] if m.jnt_limited[j] else -np.pi for j in other])
    upper = np.array([m.jnt_range[j, 1] if m.jnt_limited[j] else np.pi for j in other])
    kps = tuple(_point(m, *kp.target, f"{cfg.path}: keypoint {kp.smpl!r}") for kp in cfg.keypoints)
    fb = (require_name(m, "body", cfg.foot.left_body, cfg.path), require_name(m, "body", cfg.foot.right_body, cfg.path))
    soles, corners, half, sole_off = [], [], [], []
    for body, site, geom in ((fb[0], cfg.foot.left_sole, cfg.foot.left_geom),
                             (fb[1], cfg.foot.right_sole, cfg.foot.right_geom)):
        sb, so = _point(m, "site", site, cfg.path)
        g = require_name(m, "geom", geom, cfg.path)
        if sb != body or int(m.geom_bodyid[g]) != body:
            raise RobotModelError(f"{cfg.path}: sole site {site!r} and foot geom {geom!r} must belong to "
                                  f"the foot body {m.body(body).name!r}")
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        R = R.reshape(3, 3)
        sx, sy, sz = m.geom_size[g]
        c = np.array([[a * sx, b * sy, -sz] for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
        corners.append(m.geom_pos[g] + c @ R.T)
        soles.append((sb, so))
        sole_off.append(so)
        half.append((float(sx), float(sy)))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    sole_z = float(np.mean([d.site(s).xpos[2] for s in (cfg.foot.left_sole, cfg.foot.right_sole)]))
    tree = kin.KinematicTree.from_model(m)
    torso = require_name(m, "body", cfg.torso_body, cfg.path)
    rest = robot_rest(tree, np.array(m.qpos0), list(kps), torso, cfg.keypoint_names, sole_z)
    return LoadedRobot(
        name=cfg.robot, xml_path=Path(xml_path), model_hash=model_hash, model=m, cfg=cfg, tree=tree,
        joint_names=names, joint_qpos=np.array([m.jnt_qposadr[j] for j in other]), lower=lower, upper=upper,
        keypoints=kps, torso_body=torso,
        head_body=require_name(m, "body", cfg.head_body, cfg.path) if cfg.head_body else None,
        foot_bodies=fb, soles=(soles[0], soles[1]), foot_corners=(corners[0], corners[1]),
        foot_half=(min(h[0] for h in half), min(h[1] for h in half)), sole_offset=(sole_off[0], sole_off[1]),
        rest=rest, mass=float(m.body_mass.sum()))


def load_robot(spec) -> LoadedRobot:
    """``RobotSpec`` (or anything with ``xml_path`` and ``config_path``) -> cached ``LoadedRobot``."""
    xml = Path(spec.xml_path)
    cfg = Path(spec.config_path)
    if not xml.is_file():
        raise RobotModelError(f"{xml}: robot MJCF not found")
    import hashlib

    digest = hashlib.sha256(xml.read_bytes()).hexdigest()
    mtime = cfg.stat().st_mtime if cfg.is_file() else 0.0
    return _load(str(xml), digest, str(cfg), mtime)
