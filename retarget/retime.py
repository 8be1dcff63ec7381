"""Balance-mode retiming: a stepping clip is slowed down (same fps, longer trajectory).

Open-loop position servos (kp 21.1, damping 1.084, armature 0.045 on this robot) give the stance
a lateral rocking mode of ~2 Hz with a damping ratio ~0.4, and they lag ~50 ms.  A human weight
shift (0.1-0.2 s of double support) excites it and the COM overshoots the stance foot.  So
``time_warp`` slows every step by ``STEP_RETIME`` and stretches each double support next to a
single support to ``DS_MIN_S``, capped at ``MAX_RETIME`` overall; ``ground_flight`` turns short
flight gaps into double support.  ``retarget.api.retarget_motion`` applies them in balance mode
and reports ``retime_factor`` and ``flight_frames_grounded``.  That is the static gait's timing
(``gait="static"``, the fallback); the dynamic gait (the default) uses ``time_warp(dynamic=True)``:
the human's pace x1.15 with only too-short double supports, swings and first/last weight shifts
stretched (``DYN_*``).  ``low_foot_support`` stands a long flight on a foot that stays low.
"""
from __future__ import annotations

import numpy as np

STEP_RETIME = 2.0       # balance mode: stepping clips are slowed by this factor ...
DS_MIN_S = 2.0          # ... and each double support next to a step stretched to this duration [s]
MAX_RETIME = 3.5        # overall slow-down cap

# the dynamic gait (``retarget.gait.zmp_reference``; the static one above is its fallback): near human pace
# (x DYN_STEP_RETIME: measured on the 30 corpus stepping/walking/turning clips of benchmarks/sim.py, x1.0
# passes all nominally but only 24 pass all five perturbed reruns, x1.15 27, x1.25 29 with one nominal
# failure), each double support between two steps at least DYN_DS_MIN_S (a generated walk has 1-frame ones),
# the first weight shift before the first step and the last one after the last step at least
# DYN_LEAD_DS_MIN_S (the COM needs ~1/omega = 0.15 s per centimetre-scale shift), <= DYN_MAX_RETIME
DYN_STEP_RETIME = 1.15
DYN_DS_MIN_S = 0.2
DYN_SS_MIN_S = 0.35     # ... and each single support (a swing) at least this long (a 0.2 s swing lands late, tilted)
DYN_LEAD_DS_MIN_S = 0.4
DYN_MAX_RETIME = 1.6


FLIGHT_GROUND_S = 0.15  # balance mode: flight gaps up to this long are grounded (longer ones are real jumps)


def ground_flight(contact: np.ndarray, fps: float, max_s: float | None = None) -> np.ndarray:
    """(T,) bool mask of the flight frames (neither foot in contact) to turn into double support:
    gaps of at most ``max_s`` -- a fast human walk's contact-detector gaps between steps, a small
    hop.  An open-loop position-servo robot cannot leave the ground, so there the swing foot is
    held where it lands (a shorter step).  Longer flights (jumps) are left alone and will fail
    the dynamic check."""
    max_s = FLIGHT_GROUND_S if max_s is None else max_s
    flight = ~contact.any(axis=1)
    out = np.zeros(len(contact), bool)
    for a, e, k in _runs(flight.astype(int)):
        if k == 1 and (e - a) / fps <= max_s + 1e-9:
            out[a:e] = True
    return out


def low_foot_support(contact: np.ndarray, height: np.ndarray, height_m: float, fps: float,
                     max_s: float | None = None) -> np.ndarray:
    """(T, 2) bool mask of the frames to put one foot in contact on: in each flight (neither foot
    in ``contact``) longer than ``max_s`` (shorter ones are ``ground_flight``'s) during which the
    lower toe stays below ``height_m`` on every frame (``height`` (T, 2) toe heights, human m), the
    foot that is lower on average over the flight.  A generated walk slides or pivots a low foot
    faster than the contact speed (0.5-0.9 m/s measured) while the other swings -- not a jump, which
    lifts both feet above the contact height; open-loop servos cannot fly, so that foot stands."""
    max_s = FLIGHT_GROUND_S if max_s is None else max_s
    return _lower_foot_in_flights(contact, height, fps, lambda a, e, n: n > max_s + 1e-9
                                  and bool(np.all(height[a:e].min(axis=1) < height_m)))


def _lower_foot_in_flights(contact: np.ndarray, height: np.ndarray, fps: float, keep) -> np.ndarray:
    """(T, 2) mask: in each flight [a, e) of ``contact`` (n s long) with ``keep(a, e, n)``, the foot lower on
    average over it."""
    out = np.zeros(contact.shape, bool)
    for a, e, k in _runs((~contact.any(axis=1)).astype(int)):
        if k == 1 and keep(a, e, (e - a) / fps):
            out[a:e, int(np.argmin(height[a:e].mean(axis=0)))] = True
    return out


HOP_MAX_S = 0.4        # balance mode, stepping clips: a flight up to this long is stood on one foot (``hop_support``)


def hop_support(contact: np.ndarray, height: np.ndarray, fps: float, min_s: float | None = None,
                max_s: float | None = None) -> np.ndarray:
    """(T, 2) bool mask of the frames to put one foot in contact on: in each flight (neither foot
    in ``contact``) longer than ``min_s`` (shorter ones are ``ground_flight``'s) and at most
    ``max_s`` long, the foot that is lower on average over the flight (``height`` (T, 2) toe
    heights, human m).  Only for a clip that steps on each foot (a walk): a generated walk hops, both
    toes 7-23 cm up for 0.2-0.4 s, where it stops or turns to do the next thing (measured on the
    session-4 model); open-loop servos cannot fly, so the robot stands on that foot and the other
    one swings on.  A clip without a step on each foot (a jump) keeps its flights."""
    min_s = FLIGHT_GROUND_S if min_s is None else min_s
    max_s = HOP_MAX_S if max_s is None else max_s
    if not steps_on_each_foot(contact):
        return np.zeros(contact.shape, bool)
    return _lower_foot_in_flights(contact, height, fps, lambda a, e, n: min_s + 1e-9 < n <= max_s + 1e-9)


def steps_on_each_foot(contact: np.ndarray) -> bool:
    """Whether a ``contact`` (T, 2) clip has single support on each foot somewhere (a walk, not a jump or a
    one-leg stand)."""
    return bool((contact[:, 0] & ~contact[:, 1]).any() and (contact[:, 1] & ~contact[:, 0]).any())


TAP_SWING_MAX_S = 0.25  # balance mode: a swing this short (human pace) [s] ...
TAP_M = 0.03            # ... that lands this close to where it lifted off [m, robot scale] is a tap (``tap_support``)


def tap_support(contact: np.ndarray, foot_xy: np.ndarray, fps: float, max_s: float | None = None,
                dist_m: float | None = None) -> np.ndarray:
    """(T, 2) bool mask of the swing frames to keep a foot down on: each swing of foot s (a gap
    between two of its stance phases) of at most ``max_s`` after which the foot lands within
    ``dist_m`` of where it lifted off (``foot_xy`` (T, 2, 2) the foot's position per frame, median
    over each stance phase).  A generated walk shuffles where it stops: a foot lifts for 0.15-0.2 s
    and comes down 1 cm away (measured on the session-4 model); the robot would shift its weight
    twice in 0.4 s for nothing and roll onto the other foot's edge, so that foot stays down."""
    from parco.cleanup import true_runs

    max_s = TAP_SWING_MAX_S if max_s is None else max_s
    dist_m = TAP_M if dist_m is None else dist_m
    out = np.zeros(contact.shape, bool)
    for s in range(2):
        runs = true_runs(contact[:, s])
        for (a0, e0), (a1, e1) in zip(runs[:-1], runs[1:]):
            p0 = np.median(foot_xy[a0:e0, s], axis=0)
            p1 = np.median(foot_xy[a1:e1, s], axis=0)
            if (a1 - e0) / fps <= max_s + 1e-9 and np.linalg.norm(p1 - p0) <= dist_m:
                out[e0:a1, s] = True
    return out


def _runs(n: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of an equal support code (left + 2 right): (start, end, code)."""
    runs, t = [], 0
    while t < len(n):
        e = t
        while e < len(n) and n[e] == n[t]:
            e += 1
        runs.append((t, e, int(n[t])))
        t = e
    return runs


def time_warp(contact: np.ndarray, fps: float, *, step_factor: float | None = None,
              ds_min_s: float | None = None, max_factor: float | None = None,
              lead_ds_min_s: float | None = None, ss_min_s: float | None = None,
              dynamic: bool = False) -> np.ndarray:
    """Output sample times (in input frames, increasing, same fps) of the balance-mode retiming.

    A clip without single support keeps its pace.  With stepping every frame interval is slowed
    by ``step_factor`` (the leg servos lag ~50 ms and lose torque at speed), and every double
    support next to a single support is stretched further until it lasts ``ds_min_s``: the COM
    must travel over the next stance foot there, slowly enough that the lagging servos do not
    overshoot it.  The overall slow-down is capped at ``max_factor``.  ``lead_ds_min_s``: the
    double support before the first and after the last single support lasts at least this long
    (default ``ds_min_s``); ``ss_min_s``: every single support lasts at least this long (default 0:
    no minimum).  ``dynamic=True``: the defaults of the dynamic gait (``DYN_*``).
    """
    if dynamic:
        step_factor = DYN_STEP_RETIME if step_factor is None else step_factor
        ds_min_s = DYN_DS_MIN_S if ds_min_s is None else ds_min_s
        max_factor = DYN_MAX_RETIME if max_factor is None else max_factor
        lead_ds_min_s = DYN_LEAD_DS_MIN_S if lead_ds_min_s is None else lead_ds_min_s
        ss_min_s = DYN_SS_MIN_S if ss_min_s is None else ss_min_s
    step_factor = STEP_RETIME if step_factor is None else step_factor
    ds_min_s = DS_MIN_S if ds_min_s is None else ds_min_s
    max_factor = MAX_RETIME if max_factor is None else max_factor
    lead_ds_min_s = ds_min_s if lead_ds_min_s is None else lead_ds_min_s
    T = len(contact)
    code = contact[:, 0].astype(int) + 2 * contact[:, 1].astype(int)
    if T < 2 or not np.isin(code, (1, 2)).any():
        return np.arange(T, dtype=float)
    dur = np.full(T - 1, float(step_factor))          # output frames per input interval
    runs = _runs(code)
    single = [k in (1, 2) for _, _, k in runs]
    first = single.index(True)
    last = len(single) - 1 - single[::-1].index(True)
    for i, (a, e, k) in enumerate(runs):
        need = ds_min_s
        if single[i] and ss_min_s:                                    # a swing of at least ss_min_s
            lo, hi = max(a - 1, 0), min(e, T - 1)
            dur[lo:hi] = np.maximum(dur[lo:hi], ss_min_s * fps / max(hi - lo, 1))
        if single[i] and i + 1 < len(runs) and single[i + 1]:        # one foot straight onto the other
            lo, hi = max(e - 2, 0), min(e + 1, T - 1)
        elif k == 3 and ((i > 0 and single[i - 1]) or (i + 1 < len(runs) and single[i + 1])):
            lo, hi = max(a - 1, 0), min(e, T - 1)     # the intervals touching the double support
            if i < first or i > last:
                need = max(ds_min_s, lead_ds_min_s)
        else:
            continue
        dur[lo:hi] = np.maximum(dur[lo:hi], need * fps / max(hi - lo, 1))
    total = dur.sum()
    cap = max_factor * (T - 1)
    if total > cap:                                   # keep the shape, cap the length
        dur *= cap / total
    dur *= max(round(dur.sum()), 1) / dur.sum()       # whole number of output frames: the last is the last
    cum = np.r_[0.0, np.cumsum(dur)]
    n_out = int(round(cum[-1])) + 1
    return np.interp(np.arange(n_out, dtype=float), cum, np.arange(T, dtype=float))


def resample(joints: np.ndarray, times: np.ndarray | float) -> np.ndarray:
    """(T, ...) -> rows at fractional input frames ``times`` (linear interpolation); a scalar
    ``times`` is a uniform slow-down factor."""
    T = len(joints)
    if np.isscalar(times):
        times = np.linspace(0.0, T - 1, int(round((T - 1) * float(times))) + 1) if T > 1 else np.zeros(1)
    tt = np.clip(np.asarray(times, float), 0, T - 1)
    if T < 2:
        return joints[np.zeros(len(tt), int)]
    i0 = np.minimum(np.floor(tt).astype(int), T - 2)
    w = (tt - i0).reshape(-1, *([1] * (joints.ndim - 1)))
    return (1 - w) * joints[i0] + w * joints[i0 + 1]
