"""``JointTrajectory``: the contract between retargeting, simulation and hardware.

Frames and units: MuJoCo world frame, z up, x forward, y left, metres; joint angles
in radians in the robot model's joint convention (zero = the MJCF's zero pose);
quaternions scalar-first (w, x, y, z) like MuJoCo.

This module is dependency-light on purpose (numpy only): ``hardware`` and ``sim``
read trajectories without importing CasADi or MuJoCo.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field

import numpy as np

from parco.contract import load_npz, save_npz, scalar
from parco.errors import ContractError

SCHEMA = "JointTrajectory/2"      # /2 added the optional ``q_planned``
SCHEMA_V1 = "JointTrajectory/1"   # still read: a /1 file is a /2 file without ``q_planned``
_HASH_TAG = "JointTrajectory/1"   # fixed prefix of ``content_hash``: old files and reports keep their hashes

# Per-frame solver status codes (``status`` field).
STATUS_OK = 0           # solved to tolerance
STATUS_ACCEPTABLE = 1   # solver stopped at an acceptable (looser) point
STATUS_FAILED = 2       # solve failed; frame holds the previous solution (``--keep-going``)
STATUS_INPUT_NAN = 3    # input frame had NaN keypoints; frame holds the previous solution
STATUS_NAMES = {STATUS_OK: "ok", STATUS_ACCEPTABLE: "acceptable", STATUS_FAILED: "failed",
                STATUS_INPUT_NAN: "input_nan"}


@dataclass(frozen=True)
class JointTrajectory:
    """A robot joint trajectory sampled at ``fps``.

    Attributes:
        robot: robot name (the MJCF model name).
        model_hash: sha256 hex of the robot model file the trajectory was solved for.
        joint_names: (n,) names of the actuated hinge joints, in column order of ``q``.
        q: (T, n) joint angles [rad]: the commanded servo targets (what hardware streams and the
            dynamic playback commands).
        base_pos: (T, 3) floating-base position in the world [m].
        base_quat: (T, 4) floating-base orientation, (w, x, y, z), unit norm.
        fps: frame rate [Hz].
        status: (T,) int8 solver status per frame (``STATUS_*``).
        residual: (T,) weighted keypoint residual per frame [m] (RMS over keypoints).
        reference: optional (T, K, 3) human keypoints scaled into the robot world frame [m].
        reference_names: (K,) names of those keypoints (SMPL-22 joint names).
        text: the prompt the motion came from, if any.
        q_planned: optional (T, n) planned (IK) joint angles [rad] before the servo feed-forward that
            ``q`` adds (``retarget.compliance``); None when ``q`` is the plan. ``planned_q`` returns
            whichever holds the pose the robot is meant to take.
    """

    robot: str
    model_hash: str
    joint_names: tuple[str, ...]
    q: np.ndarray
    base_pos: np.ndarray
    base_quat: np.ndarray
    fps: float
    status: np.ndarray | None = None
    residual: np.ndarray | None = None
    reference: np.ndarray | None = None
    reference_names: tuple[str, ...] = ()
    text: str = ""
    q_planned: np.ndarray | None = None
    _path: str = field(default="<memory>", repr=False, compare=False)

    def __post_init__(self) -> None:
        where = self._path
        names = tuple(str(n) for n in self.joint_names)
        object.__setattr__(self, "joint_names", names)
        q = np.asarray(self.q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != len(names):
            raise ContractError(where, f"q has shape {q.shape}, expected (T, {len(names)}) for {len(names)} joints")
        T = q.shape[0]
        if T < 1:
            raise ContractError(where, "trajectory has zero frames; expected at least 1")
        pos = np.asarray(self.base_pos, dtype=np.float64)
        quat = np.asarray(self.base_quat, dtype=np.float64)
        if pos.shape != (T, 3):
            raise ContractError(where, f"base_pos has shape {pos.shape}, expected ({T}, 3)")
        if quat.shape != (T, 4):
            raise ContractError(where, f"base_quat has shape {quat.shape}, expected ({T}, 4)")
        for name, arr in (("q", q), ("base_pos", pos), ("base_quat", quat)):
            if not np.isfinite(arr).all():
                bad = np.flatnonzero(~np.isfinite(arr.reshape(T, -1)).all(axis=1))
                raise ContractError(where, f"{name} contains NaN/inf at frames {bad[:5].tolist()}")
        norms = np.linalg.norm(quat, axis=1)
        if np.abs(norms - 1).max() > 1e-6:
            raise ContractError(where, f"base_quat is not unit norm (max |‖q‖-1| = {np.abs(norms - 1).max():.2e})")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ContractError(where, f"fps is {self.fps}, expected a positive number")
        status = np.zeros(T, np.int8) if self.status is None else np.asarray(self.status, np.int8)
        residual = np.zeros(T) if self.residual is None else np.asarray(self.residual, np.float64)
        if status.shape != (T,) or residual.shape != (T,):
            raise ContractError(where, f"status/residual have shapes {status.shape}/{residual.shape}, expected ({T},)")
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "base_pos", pos)
        object.__setattr__(self, "base_quat", quat)
        object.__setattr__(self, "fps", float(self.fps))
        object.__setattr__(self, "status", status)
        object.__setattr__(self, "residual", residual)
        if self.reference is not None:
            ref = np.asarray(self.reference, dtype=np.float64)
            if ref.ndim != 3 or ref.shape[0] != T or ref.shape[2] != 3 or ref.shape[1] != len(self.reference_names):
                raise ContractError(where, f"reference has shape {ref.shape}, expected ({T}, "
                                           f"{len(self.reference_names)}, 3)")
            object.__setattr__(self, "reference", ref)
        object.__setattr__(self, "reference_names", tuple(str(n) for n in self.reference_names))
        if self.q_planned is not None:
            qp = np.asarray(self.q_planned, dtype=np.float64)
            if qp.shape != q.shape:
                raise ContractError(where, f"q_planned has shape {qp.shape}, expected {q.shape} like q "
                                           f"(the same frames and joints), or leave it out")
            if not np.isfinite(qp).all():
                bad = np.flatnonzero(~np.isfinite(qp).all(axis=1))
                raise ContractError(where, f"q_planned contains NaN/inf at frames {bad[:5].tolist()}")
            object.__setattr__(self, "q_planned", qp)

    @property
    def n_frames(self) -> int:
        return int(self.q.shape[0])

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    @property
    def planned_q(self) -> np.ndarray:
        """(T, n) the planned pose [rad]: ``q_planned`` when stored, else ``q``."""
        return self.q if self.q_planned is None else self.q_planned

    def content_hash(self) -> str:
        """sha256 over robot, joint names, fps and the motion arrays (stable across save/load).

        ``q_planned`` counts when present; without it the hash is the one a /1 file had.
        """
        h = hashlib.sha256()
        h.update(f"{_HASH_TAG}|{self.robot}|{self.model_hash}|{','.join(self.joint_names)}|{self.fps!r}".encode())
        arrays = (self.q, self.base_pos, self.base_quat) + (() if self.q_planned is None else (self.q_planned,))
        for i, arr in enumerate(arrays):
            if i == 3:
                h.update(b"|q_planned")
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        return h.hexdigest()

    def save(self, path: str | os.PathLike) -> None:
        save_npz(path, SCHEMA, {
            "robot": self.robot, "model_hash": self.model_hash,
            "joint_names": np.asarray(self.joint_names, dtype=str), "q": self.q,
            "base_pos": self.base_pos, "base_quat": self.base_quat, "fps": self.fps,
            "status": self.status, "residual": self.residual, "reference": self.reference,
            "reference_names": np.asarray(self.reference_names, dtype=str), "text": self.text,
            "q_planned": self.q_planned,
        })

    @classmethod
    def load(cls, path: str | os.PathLike) -> "JointTrajectory":
        data = load_npz(path, SCHEMA, older=(SCHEMA_V1,))   # a /1 file is a /2 without q_planned
        for key in ("q", "base_pos", "base_quat", "joint_names"):
            if key not in data:
                raise ContractError(path, f"missing field {key!r}")
        return cls(
            robot=scalar(data, "robot", path), model_hash=scalar(data, "model_hash", path),
            joint_names=tuple(data["joint_names"].tolist()), q=data["q"], base_pos=data["base_pos"],
            base_quat=data["base_quat"], fps=scalar(data, "fps", path, float),
            status=data.get("status"), residual=data.get("residual"), reference=data.get("reference"),
            reference_names=tuple(data["reference_names"].tolist()) if "reference_names" in data else (),
            text=str(data.get("text", "")), q_planned=data.get("q_planned"), _path=str(path),
        )
