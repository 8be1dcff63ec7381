"""CasADi/IPOPT inverse kinematics (the only module that imports ``casadi``).

Per frame ``t`` the decision vector is ``x = [p (3), w (3), q (n)]``: base position [m], a base
rotation increment and the joint angles [rad].  The base rotation is ``R = R_ref R(w)`` with
``R(w)`` the rotation of the unit quaternion ``normalise([1, w/2])`` and ``R_ref`` the previous
frame's base rotation: a local chart, smooth at ``w = 0``, re-centred every frame (no gimbal lock).

    min  sum_k w_k |FK_k(x) - p*_k|^2 + w_t |R_torso - R*|_F^2 + w_f sum_feet |R_foot - R*_foot|^2
         + w_h |R_head - R*_head|^2 + w_post |q|^2 + w_s |x - x_prev|^2
    s.t. lower <= q <= upper,  |q - q_prev| <= max_speed / fps        (bounds, per frame)
         foot box bottom corners z >= 0                                 (never below ground)
         stance foot: sole z = 0, sole xy = anchor (once landed),       (on the ground, no sliding,
                      foot z-axis = world z                               flat)
         |sole_L xy - sole_R xy| >= min_separation                      (feet never cross)

The NLP (SX graph, exact Hessian, MUMPS) is built once per robot and cached; every frame only
changes parameters and bounds.  Its functions are compiled to C once per generated source and
cached on disk (``_compiled_library``: by default in a background compile that a later run uses;
``PARCO_IK_JIT=wait`` compiles first, ``PARCO_IK_JIT=0`` keeps the SX virtual machine).  Primal
and dual variables are warm-started from the previous frame (``warm_start_init_point``).
``WindowSolver`` (windowed smoothing) and ``com_qp`` (the balance preview QP) serve
``retarget.window``.
"""
from __future__ import annotations

import functools
import os
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from parco import cbuild
from retarget import kinematics as kin
from retarget.errors import RetargetError
from retarget.robot_model import LoadedRobot
from retarget.trajectory import STATUS_ACCEPTABLE, STATUS_FAILED, STATUS_OK


# Warm-started per-frame solve.  Costs are weighted m^2 (~1e-3 at the optimum), scaled by 10: tol 5e-3
# asks for an unscaled gradient of 5e-4 (the keypoint error is the same as with 1e-5 to 0.01 mm median);
# rows are metres: 0.01 mm at tol, 0.1 mm at the acceptable level (the bound ``FrameSolver.solve``
# checks).  The barrier stays at mu 1e-6 (monotone): the start is already near the optimum with its
# multipliers, so the adaptive mu oracle's extra work buys nothing (measured: same error, 2.5 instead
# of 3.0 iterations per frame on the benchmark clips).
IPOPT_WARM = {
    "print_level": 0, "sb": "yes", "tol": 5e-3, "acceptable_tol": 1e-2, "acceptable_iter": 2,
    "acceptable_constr_viol_tol": 1e-4, "constr_viol_tol": 1e-5, "max_iter": 40,
    "mu_strategy": "monotone", "mu_init": 1e-6, "nlp_scaling_method": "none", "obj_scaling_factor": 10.0,
    "warm_start_init_point": "yes", "warm_start_bound_push": 1e-6, "warm_start_slack_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6, "hessian_approximation": "exact", "linear_solver": "mumps",
}
IPOPT_COLD = {"print_level": 0, "sb": "yes", "tol": 1e-6, "acceptable_tol": 1e-4, "max_iter": 300,
              "hessian_approximation": "exact", "linear_solver": "mumps", "obj_scaling_factor": 100.0}
# casadi-side options: no timing records, no parameter multipliers (an extra Jacobian per call)
NLPSOL_OPTS = {"print_time": False, "record_time": False, "calc_lam_p": False, "bound_consistency": False}
_OK = {"Solve_Succeeded"}
BALANCE_PENALTY = 10.0    # L1 weight on support-polygon violation [1/m] (exact penalty when multipliers < it)
_ACCEPT = {"Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small"}


# ---- compiled NLP functions (CasADi code generation + gcc, cached) ---------------------------
JIT_ENV = "PARCO_IK_JIT"        # "background" (default), "wait" (or "1") or "0" (never compile); see _compiled_library
JIT_CACHE_ENV = "PARCO_IK_CACHE"  # cache folder (default $XDG_CACHE_HOME/parco_bridge/ik, else ~/.cache/...)
JIT_CFLAGS = ("-O1", "-fPIC", "-shared")   # -O1: ~10 s per NLP, runs as fast as -O2 (which takes ~40 s)
_NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad")
JIT_STATUS: dict[str, str] = {}  # NLP name -> "compiled", "cached", "off" or why it fell back to SX


def jit_cache_dir() -> Path:
    """Where compiled NLP libraries are kept (one file per generated source)."""
    env = os.environ.get(JIT_CACHE_ENV)
    if env:
        return Path(env)
    return cbuild.cache_root() / "ik"


def _compiled_library(name: str, prob: dict) -> Path | None:
    """A shared library holding the NLP's oracle functions, or None (JIT off, no compiler, error).

    The C source CasADi generates for the problem is hashed (with the CasADi version and the
    flags), so a cached library always matches the model, the config weights and the NLP layout;
    nothing is compiled when a library with that hash exists.  ``PARCO_IK_JIT``: ``background``
    (default) starts a detached compile and solves this run on the SX virtual machine, so no run
    waits for gcc; ``wait`` (or ``1``) compiles now (benchmarks); ``0`` never compiles.  Any failure
    falls back to the SX virtual machine (same results, ~0.3 ms slower per frame); the reason is
    kept in ``JIT_STATUS``.
    """
    mode = os.environ.get(JIT_ENV, "background").strip().lower()
    if mode in ("0", "no", "off", "false"):
        JIT_STATUS[name] = "off"
        return None
    cc = cbuild.find_compiler()
    if cc is None:
        JIT_STATUS[name] = "no C compiler on PATH"
        return None
    sx = ca.nlpsol("nlp", "ipopt", prob, {"ipopt": {"print_level": 0, "sb": "yes"}, "print_time": False})
    cg = ca.CodeGenerator("parco_ik", {"with_header": False})
    cg.add(sx.oracle())
    for fn in _NLP_FUNCTIONS:
        cg.add(sx.get_function(fn))
    src = cg.dump()
    key = cbuild.source_key(ca.__version__, " ".join(JIT_CFLAGS), src)
    folder = jit_cache_dir()
    lib = folder / f"ik_{key}.so"
    if lib.is_file():
        JIT_STATUS[name] = "cached"
        return lib
    if mode not in ("1", "yes", "on", "true", "wait"):
        _compile_in_background(name, cc, src, folder, key)
        return None
    try:
        cbuild.compile_library(cc, src, JIT_CFLAGS, lib, ("-lm",), name="parco_ik")
    except (OSError, subprocess.SubprocessError) as exc:
        JIT_STATUS[name] = f"compile failed ({type(exc).__name__})"
        return None
    JIT_STATUS[name] = "compiled"
    return lib


_BUILD_STALE_S = 900.0   # a build marker older than this is from a compile that died


def _compile_in_background(name: str, cc: str, src: str, folder: Path, key: str) -> None:
    """Start a detached, low-priority compile of ``src`` into ``folder/ik_<key>.so`` and return.

    The default mode: a first run on a new machine (or a new config) solves on the SX virtual
    machine at once instead of waiting ~10 s for gcc, and later runs find the library.  The source
    file doubles as the build marker, so concurrent processes start one compile per key; the
    library appears by an atomic rename, and the marker is removed whatever gcc does.
    """
    c_file = folder / f"ik_{key}.build.c"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(c_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            if time.time() - c_file.stat().st_mtime < _BUILD_STALE_S:
                JIT_STATUS[name] = "compiling in background (another process)"
                return
            c_file.unlink(missing_ok=True)
            fd = os.open(c_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(fd, "w") as f:
            f.write(src)
        so_tmp, lib = folder / f"ik_{key}.build.so", folder / f"ik_{key}.so"
        nice = [shutil.which("nice"), "-n", "10"] if shutil.which("nice") else []
        script = ('c="$1"; tmp="$2"; lib="$3"; shift 3; trap \'rm -f "$c" "$tmp"\' EXIT; '
                  '"$@" >/dev/null 2>&1 && mv -f "$tmp" "$lib"')
        cmd = ["sh", "-c", script, "sh", str(c_file), str(so_tmp), str(lib),
               *nice, cc, *JIT_CFLAGS, str(c_file), "-o", str(so_tmp), "-lm"]
        subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)
    except OSError as exc:
        c_file.unlink(missing_ok=True)
        JIT_STATUS[name] = f"background compile not started ({type(exc).__name__})"
        return
    JIT_STATUS[name] = "compiling in background (a later run uses it)"


def _nlpsol(name: str, prob: dict, ipopt: dict, lib: Path | None) -> ca.Function:
    opts = {"ipopt": ipopt, **NLPSOL_OPTS}
    if lib is not None:
        try:
            return ca.nlpsol(name, "ipopt", str(lib), opts)
        except RuntimeError:            # unloadable library (e.g. another architecture): SX instead
            JIT_STATUS[name] = "library failed to load"
    return ca.nlpsol(name, "ipopt", prob, opts)


class IKFailed(RetargetError):
    """IPOPT could not solve a frame.

    Attributes:
        frame: frame index in the motion.
        status: IPOPT return status (or ``"unreachable"`` when the residual exceeds the config's
            ``max_residual_m``).
        stats: dict of solver statistics (iterations, constraint violation, residual [m]...).
    """

    def __init__(self, frame: int, status: str, stats: dict):
        self.frame, self.status, self.stats = int(frame), str(status), dict(stats)
        super().__init__(f"IK failed at frame {frame}: {status} ({', '.join(f'{k}={v}' for k, v in stats.items())}); "
                         f"pass --keep-going to flag failed frames instead, or check the motion near that frame")


def rot_from_w(w) -> list:
    """Rotation matrix of ``normalise([1, w/2])`` (w: 3 scalars, numeric or SX)."""
    return kin.quat_to_mat(kin.normalise_quat([1.0, w[0] / 2, w[1] / 2, w[2] / 2], ca))


def _quat_mul(a, b) -> list:
    """Hamilton product of two quaternions (w, x, y, z): numbers or CasADi scalars."""
    return [a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]]


def quat_from_w(quat_ref: np.ndarray, w: np.ndarray) -> np.ndarray:
    dq = np.array([1.0, *(np.asarray(w) / 2)])
    dq /= np.linalg.norm(dq)
    q = np.array(_quat_mul(quat_ref, dq))
    return q / np.linalg.norm(q)


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (w, x, y, z), w >= 0."""
    tr = np.trace(R)
    if tr > 0:
        s = 2 * np.sqrt(tr + 1)
        q = np.array([s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _m(rows) -> ca.SX:
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


def fk_function(robot: LoadedRobot) -> ca.Function:
    """``qpos (nq) -> (xpos (nbody, 3), xmat (nbody, 9))`` as a CasADi Function (MuJoCo layout)."""
    q = ca.SX.sym("qpos", robot.tree.nq)
    pos, rot = kin.forward(robot.tree, [q[i] for i in range(robot.tree.nq)], ca)
    xpos = ca.vertcat(*[ca.horzcat(*p) for p in pos])
    xmat = ca.vertcat(*[ca.horzcat(*[r[i][j] for i in range(3) for j in range(3)]) for r in rot])
    return ca.Function("fk", [q], [xpos, xmat])


@dataclass(frozen=True, eq=False)
class Features:
    """``feat(x, R_ref)`` -> keypoints (K, 3), torso R, feet R (2 x 9), head R, soles (2, 3),
    foot corners (8, 3), COM (3), toe/heel points (4, 3: L toe, L heel, R toe, R heel); every
    rotation flattened row-major."""

    fn: ca.Function
    nx: int
    K: int


@functools.lru_cache(maxsize=8)
def features(robot: LoadedRobot) -> Features:
    n = robot.n
    x = ca.SX.sym("x", 6 + n)
    rref = ca.SX.sym("R_ref", 9)
    Rref = [[rref[3 * i + j] for j in range(3)] for i in range(3)]
    base_R = kin.matmul(Rref, rot_from_w([x[3], x[4], x[5]]))
    qpos: list = [0.0] * robot.tree.nq
    qpos[0:3] = [x[0], x[1], x[2]]
    qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
    for i, a in enumerate(robot.joint_qpos):
        qpos[int(a)] = x[6 + i]
    pos, rot = kin.forward(robot.tree, qpos, ca, base_rot=base_R)
    kps = [kin.point(pos, rot, b, off.tolist()) for b, off in robot.keypoints]
    flat = lambda r: ca.vertcat(*[r[i][j] for i in range(3) for j in range(3)])  # noqa: E731
    feet = [flat(rot[b]) for b in robot.foot_bodies]
    head = flat(rot[robot.head_body]) if robot.head_body is not None else ca.SX.zeros(9)
    soles = [kin.point(pos, rot, b, off.tolist()) for b, off in robot.soles]
    # toe and heel points on each sole (mid front / mid back edge of the foot box)
    ends = [kin.point(pos, rot, b, cs[idx].mean(axis=0).tolist())
            for b, cs in zip(robot.foot_bodies, robot.foot_corners) for idx in ([0, 1], [2, 3])]
    corners = [kin.point(pos, rot, b, c.tolist()) for b, cs in zip(robot.foot_bodies, robot.foot_corners) for c in cs]
    com = kin.centre_of_mass(robot.tree, pos, rot)
    fn = ca.Function("feat", [x, rref], [_m(kps), flat(rot[robot.torso_body]), ca.horzcat(*feet).T, head,
                                         _m(soles), _m(corners), ca.vertcat(*com), _m(ends)],
                     ["x", "R_ref"], ["kp", "torso", "feet", "head", "soles", "corners", "com", "ends"])
    return Features(fn, 6 + n, len(robot.keypoints))


@dataclass
class FrameResult:
    x: np.ndarray          # (6 + n,) solution in the local chart
    base_quat: np.ndarray  # (4,) w, x, y, z
    lam_x: np.ndarray
    lam_g: np.ndarray
    status: int
    ipopt_status: str
    iters: int
    residual: float        # RMS keypoint error [m]
    soles: np.ndarray      # (2, 3)
    seconds: float
    feet: np.ndarray | None = None   # (2, 9) foot rotations, row-major
    com: np.ndarray | None = None    # (3,)


class FrameSolver:
    """Per-frame IK NLP for one robot, built once (see the module docstring).

    ``constraints=False`` drops every row (ground, stance, separation): only the costs and the
    variable bounds remain -- the problem a differential-IK library such as mink solves, used by
    ``benchmarks/retarget.py`` for a like-for-like comparison.

    Each solve is one call of a CasADi Function wrapping ``nlpsol``: one packed input vector
    (initial guess, parameters, bounds, multipliers) and one packed output vector (solution,
    multipliers, rows, residual, soles, foot rotations, COM, base quaternion), both numpy arrays
    bound to the Function's buffer, so a frame converts nothing between numpy and CasADi (each
    numpy->DM conversion costs ~20 us).
    """

    N_G = 21   # corners 8, sole z 2, sole xy 4, flat 4, separation 3 (sole, toe, heel pairs)

    def __init__(self, robot: LoadedRobot, constraints: bool = True):
        self.robot = robot
        self.constraints = bool(constraints)
        cfg = robot.cfg
        F = features(robot)
        self.feat = F
        K, nx = F.K, F.nx
        x = ca.SX.sym("x", nx)
        tgt = ca.SX.sym("tgt", K, 3)
        rref = ca.SX.sym("R_ref", 9)
        xprev = ca.SX.sym("x_prev", nx)
        rt = ca.SX.sym("R_torso", 9)
        rf = ca.SX.sym("R_feet", 18)
        rh = ca.SX.sym("R_head", 9)
        anchor = ca.SX.sym("anchor", 4)
        com_t = ca.SX.sym("com_target", 3)      # (x, y, weight): balance pass only, weight 0 otherwise
        kp, torso, feet, head, soles, corners, com, ends = F.fn(x, rref)
        wk = np.array([k.weight for k in cfg.keypoints])
        err = kp - tgt
        f = ca.sum1(ca.DM(wk) * ca.sum2(err * err))
        f += cfg.torso_weight * ca.sumsqr(torso - rt)
        f += cfg.foot.weight * (ca.sumsqr(feet[0, :].T - rf[0:9]) + ca.sumsqr(feet[1, :].T - rf[9:18]))
        if robot.head_body is not None and cfg.head_weight > 0:
            f += cfg.head_weight * ca.sumsqr(head - rh)
        f += cfg.posture_weight * ca.sumsqr(x[6:])
        if cfg.smooth_weight > 0:
            f += cfg.smooth_weight * ca.sumsqr(x - xprev)
        f += com_t[2] * ca.sumsqr(com[0:2] - com_t[0:2])
        if self.constraints:
            d = soles[0, 0:2] - soles[1, 0:2]
            g = ca.vertcat(corners[:, 2], soles[:, 2],
                           (soles[0, 0:2] - anchor[0:2].T).T, (soles[1, 0:2] - anchor[2:4].T).T,
                           feet[0, 2], feet[0, 5], feet[1, 2], feet[1, 5], ca.sumsqr(d),
                           ca.sumsqr(ends[0, 0:2] - ends[2, 0:2]), ca.sumsqr(ends[1, 0:2] - ends[3, 0:2]))
        else:
            g = ca.SX(0, 1)
        self.n_g = int(g.shape[0])
        p = ca.vertcat(ca.vec(tgt), rref, xprev, rt, rf, rh, anchor, com_t)
        self.np_ = int(p.shape[0])
        prob = {"x": x, "p": p, "f": f, "g": g}
        name = "ik" if self.constraints else "ik_bounds_only"
        lib = _compiled_library(name, prob)
        self.jit = JIT_STATUS.get(name, "off")
        self.warm = _nlpsol(name + "_warm", prob, IPOPT_WARM, lib)
        self.cold = _nlpsol(name + "_cold", prob, IPOPT_COLD, lib)
        if lib is not None and JIT_STATUS.get(name + "_warm") == "library failed to load":
            self.jit = JIT_STATUS[name + "_warm"]
        self.sep2 = cfg.foot.min_separation_m ** 2
        # packed input: x guess, tgt (column-major), quat_ref, x_prev, R_torso, R_feet, R_head, anchor,
        # com_target, q_prev, dq_max, lbg, ubg, lam_x0, lam_g0
        ng, n = self.n_g, robot.n
        sizes = [nx, 3 * K, 4, nx, 9, 18, 9, 4, 3, n, n, ng, ng, nx, ng]
        self._offsets = np.cumsum([0] + sizes)
        self._lo6, self._hi6 = np.full(6, -np.inf), np.full(6, np.inf)
        self._gb: dict = {}
        self._step = {kind: self._stepper(solver, sizes) for kind, solver in (("warm", self.warm), ("cold", self.cold))}
        # zero-copy I/O: numpy arrays bound to the Functions' buffers (no numpy<->DM conversion per frame)
        self._z = np.zeros(int(sum(sizes)))
        self._out = np.zeros(int(self._step["warm"].nnz_out(0)))
        self._buf = {}
        for kind, step in self._step.items():
            buf, trigger = step.buffer()
            buf.set_arg(0, memoryview(self._z))
            buf.set_res(0, memoryview(self._out))
            self._buf[kind] = (buf, trigger)
        self._lock = threading.Lock()

    def _stepper(self, solver: ca.Function, sizes: list[int]) -> ca.Function:
        """One frame as one Function: bounds from the previous pose and the speed bound, the initial
        guess clipped into them, the NLP solve, then the features of the solution and the bound
        violation, all packed into one output vector (layout: ``solve``)."""
        K, ng = self.feat.K, self.n_g
        z = ca.MX.sym("z", int(sum(sizes)))
        xg, tgt, quat, xprev, rt, rf, rh, anc, comt, qprev, dq, lbg, ubg, lamx, lamg = \
            ca.vertsplit(z, [int(o) for o in self._offsets])
        lbx = ca.vertcat(ca.DM(self._lo6), ca.fmax(ca.DM(self.robot.lower), qprev - dq))
        ubx = ca.vertcat(ca.DM(self._hi6), ca.fmin(ca.DM(self.robot.upper), qprev + dq))
        x0 = ca.fmin(ca.fmax(xg, lbx), ubx)
        qs = [quat[i] for i in range(4)]
        R = kin.quat_to_mat(qs)
        rref = ca.vertcat(*[R[i][j] for i in range(3) for j in range(3)])
        p = ca.vertcat(tgt, rref, xprev, rt, rf, rh, anc, comt)
        sol = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, lam_x0=lamx, lam_g0=lamg)
        xs = sol["x"]
        viol = ca.fmax(ca.mmax(lbx - xs), ca.mmax(xs - ubx))
        if ng:
            viol = ca.fmax(viol, ca.fmax(ca.mmax(lbg - sol["g"]), ca.mmax(sol["g"] - ubg)))
        kp, torso, feet, head, soles, corners, com, ends = self.feat.fn(xs, rref)
        err = kp - ca.reshape(tgt, K, 3)
        res = ca.sqrt(ca.sumsqr(err) / K)
        dqw = [1.0, xs[3] / 2, xs[4] / 2, xs[5] / 2]
        qn = _quat_mul(qs, kin.normalise_quat(dqw, ca))
        quat_new = ca.vertcat(*kin.normalise_quat(qn, ca))
        out = ca.vertcat(xs, sol["lam_x"], sol["lam_g"] if ng else ca.MX(0, 1), ca.fmax(viol, 0), res,
                         ca.vec(soles.T), ca.vec(feet.T), com, quat_new)
        return ca.Function("step_" + solver.name(), [z], [out])

    def g_bounds(self, contact: np.ndarray, anchors: np.ndarray | None, relax: bool = False,
                 clearance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Constraint bounds for one frame; ``anchors`` (2, 2) sole xy to hold (NaN = free).

        Swing foot: its four bottom corners z >= 0.  Stance foot: sole z = 0 and foot z-axis
        vertical (equalities, which imply the corners are on the ground, so those rows are freed to
        keep the active set independent), sole xy = anchor once the foot has landed.
        ``relax`` keeps only the ground and separation rows (fallback when stance is infeasible).
        ``clearance`` (2,) [m]: a swing foot's corners at least this high (balance mode: the
        servos' sag and lag must not scuff the swing foot on the floor).
        Without rows (``constraints=False``) both arrays are empty.
        """
        if not self.constraints:
            return np.zeros(0), np.zeros(0)
        lb = np.full(self.N_G, -np.inf)
        ub = np.full(self.N_G, np.inf)
        lb[0:8] = 0.0                               # corners above ground
        lb[18:21] = self.sep2
        if relax:
            return lb, ub
        if clearance is not None:
            for s in range(2):
                if not contact[s]:
                    lb[4 * s:4 * s + 4] = max(float(clearance[s]), 0.0)
        for s in range(2):
            if contact[s]:
                lb[4 * s:4 * s + 4] = -np.inf
                lb[8 + s] = ub[8 + s] = 0.0
                lb[14 + 2 * s:16 + 2 * s] = ub[14 + 2 * s:16 + 2 * s] = 0.0
                if anchors is not None and np.isfinite(anchors[s]).all():
                    lb[10 + 2 * s:12 + 2 * s] = ub[10 + 2 * s:12 + 2 * s] = 0.0
        return lb, ub

    def x_bounds(self, q_prev: np.ndarray | None, dq_max: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.robot.lower, self.robot.upper
        if q_prev is not None:
            lo = np.maximum(lo, q_prev - dq_max)
            hi = np.minimum(hi, q_prev + dq_max)
        return np.concatenate((self._lo6, lo)), np.concatenate((self._hi6, hi))

    def solve(self, frame: int, tgt: np.ndarray, quat_ref: np.ndarray, x_prev: np.ndarray,
              rt: np.ndarray, rf: np.ndarray, rh: np.ndarray, contact: np.ndarray, anchors: np.ndarray | None,
              q_prev: np.ndarray | None, dq_max: float, warm: FrameResult | None,
              com_target: np.ndarray | None = None, x_guess: np.ndarray | None = None,
              clearance: np.ndarray | None = None) -> FrameResult:
        """Solve one frame; ``x_prev`` is in the chart of ``quat_ref`` (its w part is zero);
        ``com_target`` = (x, y, weight) pulls the COM (balance pass)."""
        t0 = time.perf_counter()
        nx, ng, n = self.feat.nx, self.n_g, self.robot.n
        anc = _ZERO4 if anchors is None else np.where(np.isfinite(anchors), anchors, 0.0).reshape(-1)
        if q_prev is None:
            q_prev, dq = np.zeros(n), np.full(n, np.inf)
        else:
            dq = np.broadcast_to(np.asarray(dq_max, float), (n,))
        head = (x_prev if x_guess is None else x_guess, np.asarray(tgt, float).reshape(-1, order="F"), quat_ref,
                x_prev, np.reshape(rt, -1), np.reshape(rf, -1), np.reshape(rh, -1), anc,
                _ZERO3 if com_target is None else com_target, q_prev, dq)
        attempts = _ATTEMPTS_WARM if warm is not None else _ATTEMPTS_COLD
        for kind, relax in attempts:
            lbg, ubg = self._bounds_cached(contact, anchors, relax, clearance)
            if kind == "warm" and warm.lam_x.shape == (nx,) and warm.lam_g.shape == (ng,):
                lam = (warm.lam_x, warm.lam_g)
            else:
                lam = (np.zeros(nx), np.zeros(ng))
            buf, trigger = self._buf[kind]
            with self._lock:
                np.concatenate(head + (lbg, ubg) + lam, out=self._z)
                trigger()
                if buf.ret():      # evaluation error (e.g. ill-posed bounds): re-run it to raise CasADi's message
                    self._step[kind].call([ca.DM(self._z)])
                out = self._out.copy()
                st = buf.stats()
            ret = st.get("return_status", "unknown")
            viol = out[2 * nx + ng]
            if ret in _OK or (ret in _ACCEPT and viol < 1e-4):
                status = STATUS_OK if (ret in _OK and not relax) else STATUS_ACCEPTABLE
                break
        else:
            xs = out[0:nx]
            return FrameResult(xs, quat_ref, np.zeros_like(xs), np.zeros(ng), STATUS_FAILED, ret,
                               int(st.get("iter_count", -1)), float("nan"), np.full((2, 3), np.nan),
                               time.perf_counter() - t0)
        i = 2 * nx + ng + 1
        return FrameResult(out[0:nx], out[i + 28:i + 32], out[nx:2 * nx], out[2 * nx:2 * nx + ng], status, ret,
                           int(st.get("iter_count", -1)), float(out[i]), out[i + 1:i + 7].reshape(2, 3),
                           time.perf_counter() - t0, out[i + 7:i + 25].reshape(2, 9), out[i + 25:i + 28])

    def _bounds_cached(self, contact, anchors, relax, clearance) -> tuple[np.ndarray, np.ndarray]:
        """``g_bounds`` memoised on its (few distinct) inputs; the arrays are shared, never written."""
        anch = (False, False) if anchors is None else tuple(bool(np.isfinite(a).all()) for a in anchors)
        key = (bool(contact[0]), bool(contact[1]), anch, relax,
               None if clearance is None else (float(clearance[0]), float(clearance[1])))
        b = self._gb.get(key)
        if b is None:
            if len(self._gb) > 4096:
                self._gb.clear()
            b = self._gb[key] = self.g_bounds(contact, anchors, relax, clearance)
        return b


_ZERO3, _ZERO4 = np.zeros(3), np.zeros(4)
_ATTEMPTS_WARM = (("warm", False), ("cold", False), ("cold", True))
_ATTEMPTS_COLD = (("cold", False), ("cold", True))


def _quat_mat(q: np.ndarray) -> np.ndarray:
    return np.array(kin.quat_to_mat(list(np.asarray(q, dtype=np.float64))))


@functools.lru_cache(maxsize=8)
def frame_solver(robot: LoadedRobot, constraints: bool | None = None) -> FrameSolver:
    """The cached per-frame solver of a robot (built once per process; see ``FrameSolver``).
    ``constraints`` defaults to ``robot.ik_constraints``."""
    return FrameSolver(robot, robot.ik_constraints if constraints is None else constraints)


class WindowSolver:
    """``N`` frames solved jointly (the windowed smoothing mode).

    Decision variables: ``x_t`` for t = 0..N-1, each in the chart of its own ``R_ref_t`` (the
    per-frame solution's base rotation).  Cost: the per-frame cost of every frame plus
    ``acc_weight * |x_{t+1} - 2 x_t + x_{t-1}|^2`` on positions and joints (the two frames before
    the window are fixed parameters, so consecutive windows join smoothly).  Constraints per frame:
    the per-frame ground/stance rows (stance soles held at the per-frame solution) and
    ``|q_t - q_{t-1}| <= dq``.  The per-frame terms are one SX Function mapped over the window
    and expanded, so IPOPT gets exact sparse Hessians.
    """

    def __init__(self, robot: LoadedRobot, N: int, fps: float):
        self.robot, self.N = robot, N
        cfg = robot.cfg
        F = features(robot)
        n, K, nx = robot.n, F.K, F.nx
        self.nx = nx
        # ---- one frame, SX ----
        x, x1, x2 = ca.SX.sym("x", nx), ca.SX.sym("x1", nx), ca.SX.sym("x2", nx)
        npf = 9 + 3 * K + 9 + 18 + 4
        pf = ca.SX.sym("pf", npf)
        rref, tgt = pf[0:9], ca.reshape(pf[9:9 + 3 * K], K, 3)
        o = 9 + 3 * K
        rt, rf, anchor = pf[o:o + 9], pf[o + 9:o + 27], pf[o + 27:o + 31]
        kp, torso, feet, head, soles, corners, com, ends = F.fn(x, rref)
        wk = ca.DM(np.array([k.weight for k in cfg.keypoints]))
        err = kp - tgt
        cost = ca.sum1(wk * ca.sum2(err * err))
        cost += cfg.torso_weight * ca.sumsqr(torso - rt)
        cost += cfg.foot.weight * (ca.sumsqr(feet[0, :].T - rf[0:9]) + ca.sumsqr(feet[1, :].T - rf[9:18]))
        if robot.head_body is not None and cfg.head_weight > 0:
            cost += cfg.head_weight * ca.sumsqr(head - rt)
        cost += cfg.posture_weight * ca.sumsqr(x[6:])
        sel = list(range(3)) + list(range(6, nx))     # base increments live in different charts
        acc = x[sel] - 2 * x1[sel] + x2[sel]
        cost += cfg.balance.acc_weight * ca.sumsqr(acc) + cfg.smooth_weight * ca.sumsqr(x[3:6])
        d = soles[0, 0:2] - soles[1, 0:2]
        rows = ca.vertcat(corners[:, 2], soles[:, 2], (soles[0, 0:2] - anchor[0:2].T).T,
                          (soles[1, 0:2] - anchor[2:4].T).T, feet[0, 2], feet[0, 5], feet[1, 2], feet[1, 5],
                          ca.sumsqr(d), ca.sumsqr(ends[0, 0:2] - ends[2, 0:2]),
                          ca.sumsqr(ends[1, 0:2] - ends[3, 0:2]), x[6:] - x1[6:])
        geo = ca.vertcat(com, feet[0, 0], feet[0, 3], feet[1, 0], feet[1, 3], soles[0, 0:2].T, soles[1, 0:2].T)
        frame = ca.Function("frame", [x, x1, x2, pf], [cost, rows, geo])
        self.rows_frame = FrameSolver.N_G + n
        # ---- window, MX over the mapped frame ----
        X = ca.MX.sym("X", nx, N)
        XB = ca.MX.sym("x_before", nx, 2)
        PF = ca.MX.sym("P", npf, N)
        X1 = ca.horzcat(XB[:, 1], X[:, : N - 1])
        X2 = ca.horzcat(XB, X[:, : N - 2]) if N >= 2 else XB[:, 0]
        C, Gr, GEO = frame.map(N)(X, X1, X2, PF)
        f = ca.sum2(C)
        g = [ca.vec(Gr)]
        zc = ca.MX.sym("z_c")
        params = [ca.vec(XB), ca.vec(PF), zc]
        xvec = ca.vec(X)
        self.n_slack = 0
        prob = {"x": xvec, "p": ca.vertcat(*params), "f": f, "g": ca.vertcat(*g)}
        opts = dict(IPOPT_COLD)
        opts.update({"tol": 1e-4, "acceptable_tol": 1e-3, "acceptable_iter": 3, "max_iter": 60,
                     "warm_start_init_point": "no"})
        self.solver = ca.nlpsol("ik_window", "ipopt", prob, {"ipopt": opts, "print_time": False, "expand": True})
        self.ng = int(prob["g"].shape[0])
        self.npf = npf

    def bounds(self, contact: np.ndarray, anchored: np.ndarray, dq: float) -> tuple[np.ndarray, np.ndarray]:
        """Row bounds for a window; ``contact`` (N, 2), ``anchored`` (N, 2) bool."""
        rob = self.robot
        lb, ub = [], []
        fs_rows = FrameSolver.N_G
        sep2 = rob.cfg.foot.min_separation_m ** 2
        for t in range(self.N):
            l = np.full(fs_rows, -np.inf)
            u = np.full(fs_rows, np.inf)
            l[0:8] = 0.0
            l[18:21] = sep2
            for s in range(2):
                if contact[t, s]:
                    l[4 * s:4 * s + 4] = -np.inf
                    l[8 + s] = u[8 + s] = 0.0
                    l[14 + 2 * s:16 + 2 * s] = u[14 + 2 * s:16 + 2 * s] = 0.0
                    if anchored[t, s]:
                        l[10 + 2 * s:12 + 2 * s] = u[10 + 2 * s:12 + 2 * s] = 0.0
            lb += [l, np.full(rob.n, -dq)]
            ub += [u, np.full(rob.n, dq)]
        return np.concatenate(lb), np.concatenate(ub)

    def solve(self, x0: np.ndarray, params: list[np.ndarray], lbx: np.ndarray, ubx: np.ndarray,
              lbg: np.ndarray, ubg: np.ndarray) -> tuple[np.ndarray, str, int, bool]:
        k = self.n_slack
        sol = self.solver(x0=np.r_[x0, np.zeros(k)], p=np.concatenate([np.ravel(p, order="F") for p in params]),
                          lbx=np.r_[lbx, np.zeros(k)], ubx=np.r_[ubx, np.full(k, np.inf)], lbg=lbg, ubg=ubg)
        st = self.solver.stats()
        ret = st.get("return_status", "unknown")
        xs = np.asarray(sol["x"]).ravel()
        g = np.asarray(sol["g"]).ravel()
        viol = float(max(np.max(lbg - g, initial=0), np.max(g - ubg, initial=0)))
        ok = ret in _OK or (ret in _ACCEPT and viol < 1e-4)
        self.last_slack = xs[self.N * self.nx:]
        return xs[: self.N * self.nx].reshape(self.N, self.nx), ret, int(st.get("iter_count", -1)), ok


@functools.lru_cache(maxsize=8)
def window_solver(robot: LoadedRobot, N: int, fps: float) -> WindowSolver:
    return WindowSolver(robot, N, fps)


def com_qp(c_ref: np.ndarray, A: list[np.ndarray], b: list[np.ndarray], zc: float, fps: float,
           acc_weight: float = 1e-4, penalty: float = BALANCE_PENALTY, A_com: list[np.ndarray] | None = None,
           b_com: list[np.ndarray] | None = None, c_target: np.ndarray | None = None,
           target_weight: float = 0.0, zmp_target: np.ndarray | None = None,
           zmp_weight: float = 0.0, ref_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Balance preview: the COM path closest to ``c_ref`` whose COM and cart-table ZMP stay in support.

    ``c_ref`` (T, 2) COM xy of the per-frame IK [m]; ``A[t]`` (m_t, 2), ``b[t]`` (m_t,) the support
    polygon of frame t as half-planes ``A c <= b`` (empty in flight).  ZMP
    ``p_t = c_t - (zc / g) (c_{t+1} - 2 c_t + c_{t-1}) fps^2`` with the clip starting and ending at
    rest (``c_{-1} = c_0``, ``c_T = c_{T-1}``).  Both point sets get one slack per frame (L1 exact
    penalty), so the QP is always feasible; returns (c (T, 2), slack (2, T)) [m].
    ``A_com``/``b_com``: a separate (tighter) polygon for the COM itself; ``c_target`` (T, 2) with
    NaN rows: points the COM is pulled to with ``target_weight`` (stance-foot centres).
    ``zmp_target`` (T, 2) with NaN rows: the ZMP reference of a dynamic gait, tracked with
    ``zmp_weight`` (``zmp_weight |p_t - p*_t|^2``: with a small ``acc_weight`` this is the
    finite-horizon form of ZMP preview control of the cart-table model); ``ref_weight`` scales
    the pull to ``c_ref`` (1: the static plan's cost).
    """
    T = len(c_ref)
    k = zc / 9.81 * fps ** 2
    nz = 2 * T + 2 * T

    def sel(t):
        return min(max(t, 0), T - 1)

    def zmp_taps(t):                          # cart-table ZMP of frame t: c_t - zc/g * (second difference)
        return ((t - 1, -k), (t, 1 + 2 * k), (t + 1, -k))

    A_com = A if A_com is None else A_com
    b_com = b if b_com is None else b_com
    ri, ci, vi, rhs = [], [], [], []          # constraint triplets (sparse: a few entries per row)
    r0 = 0
    for t in range(T):
        for kind in (0, 1):                   # 0: COM, 1: ZMP
            At, bt = (A_com[t], b_com[t]) if kind == 0 else (A[t], b[t])
            m = len(At)
            if m == 0:
                continue
            taps = ((t, 1.0),) if kind == 0 else zmp_taps(t)
            for tt, w in taps:
                for a in range(2):
                    ri += list(range(r0, r0 + m))
                    ci += [2 * sel(tt) + a] * m
                    vi += list(w * At[:, a])
            ri += list(range(r0, r0 + m))
            ci += [2 * T + 2 * t + kind] * m
            vi += [-1.0] * m
            rhs.append(bt)
            r0 += m
    if not rhs:
        return c_ref.copy(), np.zeros((2, T))
    # Hessian: 2 I + 2 acc_weight fps^4 D^T D on the COM block (D: second differences), 0 on slacks
    hi, hj, hv = list(range(2 * T)), list(range(2 * T)), [2.0 * ref_weight] * (2 * T)
    wa = 2 * acc_weight * fps ** 4
    for t in range(1, T - 1):
        for a in range(2):
            idx = [2 * (t - 1) + a, 2 * t + a, 2 * (t + 1) + a]
            co = (1.0, -2.0, 1.0)
            for i, ci_ in zip(idx, co):
                for j, cj in zip(idx, co):
                    hi.append(i)
                    hj.append(j)
                    hv.append(wa * ci_ * cj)
    g = np.zeros(nz)
    g[: 2 * T] = -2 * ref_weight * c_ref.reshape(-1)
    if zmp_target is not None and zmp_weight > 0:      # + w |M c - p*|^2 on the frames with a target
        from scipy.sparse import coo_matrix

        pt = np.asarray(zmp_target, float).reshape(-1)
        on = np.flatnonzero(np.isfinite(pt))
        mr, mc, mv = [], [], []                  # M: c (2T) -> cart-table ZMP (2T), rest at both ends
        for t in range(T):
            for a in range(2):
                for tt, w in zmp_taps(t):
                    mr.append(2 * t + a)
                    mc.append(2 * sel(tt) + a)
                    mv.append(w)
        M = coo_matrix((mv, (mr, mc)), shape=(2 * T, 2 * T)).tocsr()[on]
        Hz = (2.0 * zmp_weight * (M.T @ M)).tocoo()
        hi += Hz.row.tolist()
        hj += Hz.col.tolist()
        hv += Hz.data.tolist()
        g[: 2 * T] -= 2.0 * zmp_weight * (M.T @ pt[on])
    if c_target is not None and target_weight > 0:     # + w |c_t - target_t|^2 where a target is given
        tgt = np.asarray(c_target, float).reshape(-1)
        on = np.flatnonzero(np.isfinite(tgt))
        hi += on.tolist()
        hj += on.tolist()
        hv += [2.0 * target_weight] * on.size
        g[on] -= 2.0 * target_weight * tgt[on]
    g[2 * T:] = penalty
    lbx = np.r_[np.full(2 * T, -np.inf), np.zeros(2 * T)]
    ub = np.concatenate(rhs)

    def dm(nr, nc, r, c, v):    # duplicates summed (coo -> csc)
        from scipy.sparse import coo_matrix

        M = coo_matrix((v, (r, c)), shape=(nr, nc)).tocsc()
        M.sum_duplicates()
        return ca.DM(ca.Sparsity(nr, nc, M.indptr.tolist(), M.indices.tolist()), M.data.tolist())

    Hs, As = dm(nz, nz, hi, hj, hv), dm(r0, nz, ri, ci, vi)
    # a convex QP; IPOPT with exact (constant) Hessian solves it in a few ms (qrqp is far slower here)
    z = ca.SX.sym("z", nz)
    prob = {"x": z, "f": 0.5 * ca.bilin(Hs, z, z) + ca.dot(ca.DM(g), z), "g": ca.mtimes(As, z)}
    qp = ca.nlpsol("com_qp", "ipopt", prob, {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8,
                                                      "hessian_constant": "yes", "jac_c_constant": "yes",
                                                      "jac_d_constant": "yes", "max_iter": 200},
                                            "print_time": False})
    sol = qp(x0=np.r_[c_ref.reshape(-1), np.zeros(2 * T)], lbx=lbx, ubx=np.inf, lbg=-np.inf, ubg=ub)
    z = np.asarray(sol["x"]).ravel()
    return z[: 2 * T].reshape(T, 2), z[2 * T:].reshape(T, 2).T
