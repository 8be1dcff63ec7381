"""Per-frame IK: recovers poses produced by the robot itself, honours bounds, fails loudly."""
from __future__ import annotations

import dataclasses
import os
import shutil
import time

import casadi as ca
import mujoco
import numpy as np
import pytest

from retarget.robot_model import load_robot
from retarget.robots import default_robot
from retarget.scaling import yaw_frames
from retarget import solver as S
from retarget.solver import IKFailed, frame_solver, mat_to_quat, _quat_mat
from retarget.trajectory import STATUS_FAILED


@pytest.fixture(scope="module")
def rob():
    return load_robot(default_robot())


def _targets_of(rob, q, base=(0.0, 0.0, 0.3095)):
    m = rob.model
    d = mujoco.MjData(m)
    d.qpos[:3] = base
    d.qpos[3:7] = (1, 0, 0, 0)
    d.qpos[7:] = q
    mujoco.mj_kinematics(m, d)
    return np.array([d.xpos[b] + d.xmat[b].reshape(3, 3) @ off for b, off in rob.keypoints])


def _solve(rob, tgt, x_prev, contact=(False, False), q_prev=None, dq=10.0, fs=None):
    fs = fs or frame_solver(rob)
    eye = np.eye(3)
    return fs.solve(0, tgt, np.array([1.0, 0, 0, 0]), x_prev, eye, np.stack([eye, eye]), eye,
                    np.array(contact), None, q_prev, dq, None)


def test_recovers_its_own_pose(rob):
    q = np.zeros(rob.n)
    names = list(rob.joint_names)
    for name, v in (("l_sho_pitch", -0.8), ("r_sho_roll", 0.6), ("l_el", 0.9), ("r_el", -0.5),
                    ("l_hip_pitch", -0.3), ("l_knee", 0.6), ("l_ank_pitch", 0.3)):
        q[names.index(name)] = v
    tgt = _targets_of(rob, q)
    x_prev = np.r_[0.0, 0.0, 0.3095, np.zeros(3), np.zeros(rob.n)]
    r = _solve(rob, tgt, x_prev)
    assert r.status != STATUS_FAILED
    assert r.residual < 3e-3                        # regularisation lag only
    arm = [names.index(n) for n in ("l_sho_pitch", "r_sho_roll", "l_el", "r_el")]
    assert np.abs(r.x[6:][arm] - q[arm]).max() < 0.05


def test_speed_bound_and_limits_are_hard(rob):
    q = np.zeros(rob.n)
    q[list(rob.joint_names).index("l_el")] = 2.0
    tgt = _targets_of(rob, q)
    x_prev = np.r_[0.0, 0.0, 0.3095, np.zeros(3), np.zeros(rob.n)]
    r = _solve(rob, tgt, x_prev, q_prev=np.zeros(rob.n), dq=0.19)
    assert np.abs(r.x[6:]).max() <= 0.19 + 1e-7          # could not follow faster than the servo
    assert (r.x[6:] >= rob.lower - 1e-7).all() and (r.x[6:] <= rob.upper + 1e-7).all()


def test_stance_foot_is_flat_on_the_ground(rob):
    q = np.zeros(rob.n)
    tgt = _targets_of(rob, q) + np.array([0.0, 0.0, -0.02])      # targets 2 cm below: must not sink
    x_prev = np.r_[0.0, 0.0, 0.3095, np.zeros(3), np.zeros(rob.n)]
    r = _solve(rob, tgt, x_prev, contact=(True, True))
    assert np.abs(r.soles[:, 2]).max() < 1e-5


def test_unreachable_target_is_a_typed_error(rob):
    from retarget.api import solve_frames
    from retarget.scaling import Targets

    tgt = _targets_of(rob, np.zeros(rob.n))[None]
    tgt[0, -1] += (0.0, 0.0, 1.5)                           # a hand 1.5 m above its shoulder
    eye = np.eye(3)[None]
    tg = Targets(rob.cfg.keypoint_names, tgt, eye, np.stack([eye, eye], 1), np.zeros((1, 2), bool), 0.27, 1.7)
    with pytest.raises(IKFailed) as info:
        solve_frames(rob, tg, 20.0, keep_going=False)
    assert info.value.frame == 0 and info.value.status == "unreachable"
    assert info.value.stats["residual_m"] > rob.cfg.max_residual_m
    out = solve_frames(rob, tg, 20.0, keep_going=True)
    assert out["status"][0] == 1                            # flagged, not raised


def test_quaternion_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(mat_to_quat(_quat_mat(q)), q, atol=1e-9)
    y = yaw_frames(np.array([[0.0, 1.0, -0.5]]))[0]
    assert np.allclose(y[:, 0], [0, 1, 0]) and np.allclose(y[:, 2], [0, 0, 1])


def test_bounds_only_nlp_has_no_rows_and_recovers_the_pose(rob):
    same = dataclasses.replace(rob, ik_constraints=False)
    fs = frame_solver(same)
    assert fs.n_g == 0 and frame_solver(rob).n_g == S.FrameSolver.N_G
    q = np.zeros(rob.n)
    names = list(rob.joint_names)
    for name, v in (("l_sho_pitch", -0.8), ("r_el", -0.5), ("l_hip_pitch", -0.3), ("l_knee", 0.6),
                    ("l_ank_pitch", 0.3)):
        q[names.index(name)] = v
    x_prev = np.r_[0.0, 0.0, 0.3095, np.zeros(3), np.zeros(rob.n)]
    r = _solve(same, _targets_of(rob, q), x_prev, contact=(True, True), fs=fs)    # contacts have no rows here
    assert r.status != STATUS_FAILED and r.residual < 3e-3 and r.lam_g.shape == (0,)
    assert np.abs(r.x[6:][[names.index("l_sho_pitch"), names.index("r_el")]] - [-0.8, -0.5]).max() < 0.05


def _tiny_nlp():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 2)
    return {"x": x, "p": p, "f": ca.sumsqr(x - p) + x[0] ** 4, "g": x[0] + x[1]}


def _tiny_solve(solver):
    return np.asarray(solver(x0=[0.0, 0.0], p=[0.3, -0.2], lbg=0.5, ubg=np.inf)["x"]).ravel()


def test_compiled_functions_are_cached_and_match_the_sx_solve(tmp_path, monkeypatch):
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv(S.JIT_ENV, "1")
    monkeypatch.setenv(S.JIT_CACHE_ENV, str(tmp_path))
    prob = _tiny_nlp()
    lib = S._compiled_library("tiny", prob)
    assert lib is not None and lib.parent == tmp_path and S.JIT_STATUS["tiny"] == "compiled"
    assert S._compiled_library("tiny", prob) == lib and S.JIT_STATUS["tiny"] == "cached"
    assert [p.name for p in tmp_path.iterdir()] == [lib.name]             # no temporary files left
    jit, sx = S._nlpsol("a", prob, S.IPOPT_COLD, lib), S._nlpsol("b", prob, S.IPOPT_COLD, None)
    assert np.allclose(_tiny_solve(jit), _tiny_solve(sx), atol=1e-10)
    assert _tiny_solve(sx).sum() > 0.5 - 1e-6                              # the row is honoured


def test_no_or_broken_compiler_falls_back_to_sx(tmp_path, monkeypatch):
    monkeypatch.setenv(S.JIT_CACHE_ENV, str(tmp_path))
    prob = _tiny_nlp()
    monkeypatch.setenv(S.JIT_ENV, "0")
    assert S._compiled_library("t0", prob) is None and S.JIT_STATUS["t0"] == "off"
    monkeypatch.setenv(S.JIT_ENV, "1")
    monkeypatch.setattr(S.shutil, "which", lambda name: None)
    assert S._compiled_library("t1", prob) is None and S.JIT_STATUS["t1"] == "no C compiler on PATH"
    monkeypatch.setattr(S.shutil, "which", lambda name: "/bin/false")     # a compiler that always fails
    assert S._compiled_library("t2", prob) is None and S.JIT_STATUS["t2"].startswith("compile failed")
    assert not list(tmp_path.glob("**/*.so"))                              # nothing half-written
    assert np.isfinite(_tiny_solve(S._nlpsol("t3", prob, S.IPOPT_COLD, None))).all()


@pytest.mark.slow
def test_compiled_frame_nlp_gives_the_sx_solution(rob, tmp_path, monkeypatch):
    if os.environ.get(S.JIT_ENV) != "1":
        pytest.skip("compiles the frame NLP (~10 s); run with PARCO_IK_JIT=1")
    monkeypatch.setenv(S.JIT_CACHE_ENV, str(tmp_path))
    monkeypatch.setenv(S.JIT_ENV, "1")
    jit = S.FrameSolver(rob)
    if jit.jit != "compiled":
        pytest.skip(f"no compiled NLP: {jit.jit}")
    monkeypatch.setenv(S.JIT_ENV, "0")
    sx = S.FrameSolver(rob)
    assert sx.jit == "off"
    q = np.zeros(rob.n)
    q[list(rob.joint_names).index("l_el")] = 0.7
    x_prev = np.r_[0.0, 0.0, 0.3095, np.zeros(3), np.zeros(rob.n)]
    a = _solve(rob, _targets_of(rob, q), x_prev, contact=(True, False), fs=jit)
    b = _solve(rob, _targets_of(rob, q), x_prev, contact=(True, False), fs=sx)
    assert a.ipopt_status == b.ipopt_status and a.iters == b.iters
    assert np.abs(a.x - b.x).max() < 1e-8 and abs(a.residual - b.residual) < 1e-10


def test_background_compile_is_used_by_a_later_run(tmp_path, monkeypatch):
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv(S.JIT_CACHE_ENV, str(tmp_path))
    monkeypatch.setenv(S.JIT_ENV, "background")
    prob = _tiny_nlp()
    assert S._compiled_library("bg", prob) is None                         # this run does not wait
    assert S.JIT_STATUS["bg"].startswith("compiling in background")
    assert S._compiled_library("bg2", prob) is None                        # one compile per source
    assert S.JIT_STATUS["bg2"] == "compiling in background (another process)"
    deadline = time.monotonic() + 60.0
    while any(".build." in p.name for p in tmp_path.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.05)
    lib = S._compiled_library("bg3", prob)
    assert lib is not None and S.JIT_STATUS["bg3"] == "cached"
    assert sorted(p.name for p in tmp_path.iterdir()) == [lib.name]      # marker and temp file gone
    assert np.allclose(_tiny_solve(S._nlpsol("bg4", prob, S.IPOPT_COLD, lib)),
                       _tiny_solve(S._nlpsol("bg5", prob, S.IPOPT_COLD, None)), atol=1e-10)


def test_failed_background_compile_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(S.JIT_CACHE_ENV, str(tmp_path))
    monkeypatch.setenv(S.JIT_ENV, "background")
    monkeypatch.setenv("CC", "false")                                      # a compiler that always fails
    assert S._compiled_library("bgf", _tiny_nlp()) is None
    deadline = time.monotonic() + 30.0
    while list(tmp_path.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.iterdir()) == []
