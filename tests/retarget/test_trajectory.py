import hashlib

import numpy as np
import pytest

from parco.contract import save_npz
from parco.errors import ContractError
from retarget.trajectory import SCHEMA, SCHEMA_V1, JointTrajectory


def _traj(T=10, n=3, **kw):
    base = dict(robot="r", model_hash="h", joint_names=[f"j{i}" for i in range(n)],
                q=np.linspace(0, 1, T * n).reshape(T, n), base_pos=np.zeros((T, 3)),
                base_quat=np.tile([1.0, 0, 0, 0], (T, 1)), fps=20.0)
    base.update(kw)
    return JointTrajectory(**base)


def test_round_trip_and_hash(tmp_path):
    t = _traj(reference=np.zeros((10, 2, 3)), reference_names=("pelvis", "head"), text="hi")
    t.save(tmp_path / "t.npz")
    back = JointTrajectory.load(tmp_path / "t.npz")
    assert back.joint_names == t.joint_names and back.reference_names == ("pelvis", "head")
    np.testing.assert_array_equal(back.q, t.q)
    assert back.content_hash() == t.content_hash()
    assert _traj(q=t.q + 1e-9).content_hash() != t.content_hash()


@pytest.mark.parametrize("kw,match", [
    (dict(q=np.zeros((10, 2))), "q has shape"),
    (dict(q=np.full((10, 3), np.nan)), "NaN"),
    (dict(base_quat=np.zeros((10, 4))), "unit norm"),
    (dict(q=np.zeros((0, 3)), base_pos=np.zeros((0, 3)), base_quat=np.zeros((0, 4))), "zero frames"),
])
def test_validation(kw, match):
    with pytest.raises(ContractError, match=match):
        _traj(**kw)


def test_q_planned_round_trip_and_hash(tmp_path):
    plain = _traj()
    t = _traj(q_planned=plain.q - 0.05)
    t.save(tmp_path / "t.npz")
    back = JointTrajectory.load(tmp_path / "t.npz")
    assert str(np.load(tmp_path / "t.npz")["schema"]) == SCHEMA == "JointTrajectory/2"
    np.testing.assert_array_equal(back.q_planned, t.q_planned)
    np.testing.assert_array_equal(back.planned_q, plain.q - 0.05)
    np.testing.assert_array_equal(back.q, plain.q)
    assert back.content_hash() == t.content_hash()
    # the plan is part of what the hash identifies; without one the hash is unchanged
    assert t.content_hash() != plain.content_hash()
    assert _traj(q_planned=plain.q - 0.06).content_hash() != t.content_hash()
    plain.save(tmp_path / "p.npz")
    again = JointTrajectory.load(tmp_path / "p.npz")
    assert again.q_planned is None and again.planned_q is again.q
    assert again.content_hash() == plain.content_hash()


def test_v1_file_still_loads_with_its_hash(tmp_path):
    t = _traj(text="old")
    arrays = {"robot": t.robot, "model_hash": t.model_hash, "joint_names": np.asarray(t.joint_names),
              "q": t.q, "base_pos": t.base_pos, "base_quat": t.base_quat, "fps": t.fps,
              "status": t.status, "residual": t.residual, "reference_names": np.asarray([], dtype=str),
              "text": t.text}
    save_npz(tmp_path / "v1.npz", SCHEMA_V1, arrays)
    back = JointTrajectory.load(tmp_path / "v1.npz")
    assert back.q_planned is None and back.text == "old"
    np.testing.assert_array_equal(back.planned_q, t.q)
    # a /1 hash is a fixed function of the /1 fields (what old BalanceReports store)
    h = hashlib.sha256(f"JointTrajectory/1|r|h|j0,j1,j2|{20.0!r}".encode())
    for arr in (t.q, t.base_pos, t.base_quat):
        h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
    assert back.content_hash() == h.hexdigest() == t.content_hash()
    save_npz(tmp_path / "v0.npz", "JointTrajectory/0", arrays)
    with pytest.raises(ContractError, match=r"v0.npz: schema is 'JointTrajectory/0', expected "
                                            r"'JointTrajectory/2' \(or the older 'JointTrajectory/1'\)$"):
        JointTrajectory.load(tmp_path / "v0.npz")


@pytest.mark.parametrize("qp,match", [
    (np.zeros((10, 2)), r"q_planned has shape \(10, 2\), expected \(10, 3\)"),
    (np.zeros((9, 3)), r"q_planned has shape \(9, 3\)"),
    (np.full((10, 3), np.inf), r"q_planned contains NaN/inf at frames \[0, 1, 2, 3, 4\]"),
])
def test_q_planned_validation(qp, match, tmp_path):
    with pytest.raises(ContractError, match=match):
        _traj(q_planned=qp)
    t = _traj()     # a file with a bad plan is refused on load too, naming the file
    arrays = {"robot": "r", "model_hash": "h", "joint_names": np.asarray(t.joint_names), "q": t.q,
              "base_pos": t.base_pos, "base_quat": t.base_quat, "fps": 20.0, "q_planned": qp}
    save_npz(tmp_path / "bad.npz", SCHEMA, arrays)
    with pytest.raises(ContractError, match="bad.npz: " + match):
        JointTrajectory.load(tmp_path / "bad.npz")
