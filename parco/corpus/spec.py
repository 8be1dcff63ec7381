"""What a corpus clip shows: actions per body part, their order, and their parameters.

A ``ClipSpec`` is a sequence of ``Segment``s ("..., then ..."). Each segment has one
root behaviour and, simultaneously, at most one leg action, one backbone action and
up to two arm actions. Every random choice (timing, amplitude, speed) is drawn here,
so rendering (``render.py``) is a pure function of the spec and ``spec.mirrored()``
renders the left/right mirror of the same motion.

Sides: ``+1`` = left, ``-1`` = right, ``0`` = none (root/backbone actions without a
direction) or both arms. Action windows of the non-root parts are fractions of their
segment's duration.

Held-out compositions (``HELDOUT_PAIRS``): pairs of simultaneous action families that
never occur together in the train or val split; clips containing one go to test, so
generalisation to unseen combinations can be measured. The list is fixed and also
written to ``heldout.json`` of every corpus.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

ROOT_ACTIONS = ("stand", "walk_forward", "walk_backward", "side_step", "turn", "jump", "squat", "sit_down")
LEG_ACTIONS = ("kick", "knee_lift", "one_leg_stand", "lunge")
BACKBONE_ACTIONS = ("bow", "lean", "twist", "look_around")
ARM_ACTIONS = ("wave", "raise", "punch", "reach_forward", "point", "swing", "arms_out", "touch_head")
BIMANUAL_ACTIONS = ("clap",)
LOCOMOTION = ("walk_forward", "walk_backward", "side_step", "turn")
# root actions whose label carries the direction (turn_left, side_step_right, ...)
DIRECTED = ("side_step", "turn", "lean")  # labels carry the direction: turn_left, lean_right

HELDOUT_PAIRS: tuple[tuple[str, str], ...] = (
    ("walk_backward", "wave"),
    ("jump", "clap"),
    ("squat", "punch"),
    ("turn", "point"),
    ("side_step", "raise"),
    ("kick", "raise"),
    ("walk_forward", "touch_head"),
    ("bow", "arms_out"),
    ("lunge", "look_around"),
)

# which simultaneous actions each root behaviour admits (probability, allowed families)
_ARMS_OK = {
    "stand": (0.75, ARM_ACTIONS + BIMANUAL_ACTIONS),
    "walk_forward": (0.6, ARM_ACTIONS + BIMANUAL_ACTIONS),
    "walk_backward": (0.6, ARM_ACTIONS + BIMANUAL_ACTIONS),
    "side_step": (0.6, ARM_ACTIONS + BIMANUAL_ACTIONS),
    "turn": (0.6, ARM_ACTIONS + BIMANUAL_ACTIONS),
    "jump": (0.4, ("raise", "arms_out", "swing", "clap")),
    "squat": (0.5, ("reach_forward", "arms_out", "raise", "point", "wave", "punch", "clap")),
    "sit_down": (0.4, ("wave", "raise", "point", "touch_head", "reach_forward", "clap")),
}
_BACKBONE_OK = {
    "stand": (0.55, BACKBONE_ACTIONS),
    "walk_forward": (0.25, ("lean", "look_around")),
    "walk_backward": (0.25, ("lean", "look_around")),
    "side_step": (0.25, ("lean", "look_around")),
    "turn": (0.2, ("look_around",)),
    "squat": (0.15, ("look_around",)),
}


@dataclass(frozen=True)
class Act:
    """One action of one part: family ``name``, ``side``, parameters, window fractions."""

    name: str
    side: int = 0
    params: tuple[tuple[str, float], ...] = ()
    start: float = 0.0  # fraction of the segment
    end: float = 1.0

    def p(self, key: str) -> float:
        return dict(self.params)[key]

    def label(self) -> str:
        """Label name: the family, with the direction for directed actions (``turn_left``)."""
        if self.name in DIRECTED:
            return f"{self.name}_{_side_word(self.side)}"
        return self.name


@dataclass(frozen=True)
class Segment:
    root: Act
    leg: Act | None = None
    backbone: Act | None = None
    arms: tuple[Act, ...] = ()

    def families(self) -> frozenset[str]:
        acts = [self.root, self.leg, self.backbone, *self.arms]
        return frozenset(a.name for a in acts if a is not None)

    def heldout_pairs(self) -> list[tuple[str, str]]:
        fam = self.families()
        return [p for p in HELDOUT_PAIRS if p[0] in fam and p[1] in fam]


@dataclass(frozen=True)
class ClipSpec:
    segments: tuple[Segment, ...]
    text_seed: int
    mirrored_from: str | None = None

    def mirrored(self) -> "ClipSpec":
        """The same clip with left and right swapped (limbs, directions, first sides)."""
        def m(a):
            return None if a is None else replace(a, side=-a.side)
        segs = tuple(Segment(m(s.root), m(s.leg), m(s.backbone), tuple(m(a) for a in s.arms))
                     for s in self.segments)
        return replace(self, segments=segs)

    def heldout_pairs(self) -> list[tuple[str, str]]:
        return sorted({p for s in self.segments for p in s.heldout_pairs()})


def _side_word(side: int) -> str:
    return {1: "left", -1: "right"}.get(side, "both")


def _u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


def _params(**kw) -> tuple[tuple[str, float], ...]:
    return tuple(sorted((k, float(v)) for k, v in kw.items()))


def _root_act(rng, name: str) -> Act:
    side = int(rng.choice((-1, 1)))
    deg = np.pi / 180
    if name == "stand":
        p = _params(duration=_u(rng, 2.0, 3.5))
    elif name == "walk_forward":
        p = _params(speed=_u(rng, 0.6, 1.0), move=_u(rng, 1.5, 3.2), step=_u(rng, 0.45, 0.55), lean=_u(rng, 0.02, 0.07))
    elif name == "walk_backward":
        p = _params(speed=_u(rng, 0.35, 0.65), move=_u(rng, 1.5, 3.0), step=_u(rng, 0.55, 0.7), lean=_u(rng, -0.03, 0.0))
    elif name == "side_step":
        p = _params(speed=_u(rng, 0.2, 0.35), move=_u(rng, 1.2, 2.5), step=_u(rng, 0.6, 0.8), lean=0.0)
    elif name == "turn":
        ang = _u(rng, 60, 180) * deg
        p = _params(angle=ang, move=ang / (_u(rng, 70, 120) * deg), step=_u(rng, 0.55, 0.7), lean=0.0)
    elif name == "jump":
        p = _params(count=1 + int(rng.random() < 0.3), height=_u(rng, 0.06, 0.18),
                    distance=0.0 if rng.random() < 0.5 else _u(rng, 0.25, 0.6),
                    crouch=_u(rng, 0.1, 0.2), prep=_u(rng, 0.3, 0.45), recover=_u(rng, 0.3, 0.5))
    elif name == "squat":
        p = _params(count=1 + int(rng.random() < 0.25), low=_u(rng, 0.52, 0.65), down=_u(rng, 0.6, 1.0),
                    hold=_u(rng, 0.3, 1.0), up=_u(rng, 0.6, 1.0))
    elif name == "sit_down":
        p = _params(low=_u(rng, 0.5, 0.58), back=_u(rng, 0.15, 0.25), down=_u(rng, 1.0, 1.5), hold=_u(rng, 1.0, 2.5))
    else:
        raise KeyError(name)
    # walks carry the first stepping foot as their side (so mirroring swaps it)
    return Act(name, side if name in LOCOMOTION else 0, p)


def _leg_act(rng, name: str) -> Act:
    side = int(rng.choice((-1, 1)))
    if name == "kick":
        p = _params(count=1 + int(rng.random() < 0.3), height=_u(rng, 0.3, 0.5), reach=_u(rng, 0.4, 0.6))
    elif name == "knee_lift":
        p = _params(count=1 + int(rng.random() < 0.3), height=_u(rng, 0.35, 0.5), fwd=_u(rng, 0.15, 0.25),
                    hold=_u(rng, 0.3, 1.0))
    elif name == "one_leg_stand":
        p = _params(back=_u(rng, 0.15, 0.25), height=_u(rng, 0.3, 0.4), hold=_u(rng, 1.0, 2.5))
    elif name == "lunge":
        p = _params(length=_u(rng, 0.4, 0.55), depth=_u(rng, 0.16, 0.26), hold=_u(rng, 0.3, 0.8))
    else:
        raise KeyError(name)
    return Act(name, side, p)


def _backbone_act(rng, name: str) -> Act:
    deg = np.pi / 180
    side = int(rng.choice((-1, 1)))
    if name == "bow":
        p = _params(angle=_u(rng, 25, 50) * deg, hold=_u(rng, 0.2, 0.6))
        side = 0
    elif name == "lean":
        p = _params(angle=_u(rng, 12, 25) * deg)
    elif name == "twist":
        p = _params(angle=_u(rng, 25, 40) * deg, cycles=1 + int(rng.random() < 0.4))
    else:  # look_around
        p = _params(angle=_u(rng, 45, 70) * deg, cycles=1 + int(rng.random() < 0.3))
    s0 = _u(rng, 0.0, 0.25)
    return Act(name, side, p, start=s0, end=_u(rng, max(s0 + 0.5, 0.75), 1.0))


def _arm_act(rng, name: str, side: int) -> Act:
    deg = np.pi / 180
    if name == "wave":
        p = _params(freq=_u(rng, 1.5, 2.5), amp=_u(rng, 0.3, 0.5), elev=_u(rng, 95, 120) * deg)
    elif name == "raise":
        p = _params(elev=_u(rng, 155, 172) * deg, azim=_u(rng, 50, 95) * deg, elbow=_u(rng, 5, 20) * deg)
    elif name == "punch":
        p = _params(count=float(rng.integers(1, 4)), azim=_u(rng, -8, 5) * deg)
    elif name == "reach_forward":
        p = _params(elev=_u(rng, 80, 100) * deg, azim=_u(rng, 0, 15) * deg, elbow=_u(rng, 3, 15) * deg)
    elif name == "point":
        p = _params(elev=_u(rng, 80, 100) * deg, azim=_u(rng, 20, 45) * deg, elbow=_u(rng, 0, 8) * deg)
    elif name == "swing":
        p = _params(amp=_u(rng, 35, 65) * deg, freq=_u(rng, 0.8, 1.4))
    elif name == "arms_out":
        p = _params(elev=_u(rng, 82, 97) * deg, azim=_u(rng, 85, 100) * deg, elbow=_u(rng, 0, 10) * deg)
    elif name == "touch_head":
        p = _params(scratch=_u(rng, 0.0, 0.03), freq=_u(rng, 2.0, 3.0))
    elif name == "clap":
        p = _params(count=float(rng.integers(2, 6)), height=_u(rng, -0.08, 0.05))
    else:
        raise KeyError(name)
    s0 = _u(rng, 0.0, 0.25)
    return Act(name, side, p, start=s0, end=_u(rng, max(s0 + 0.55, 0.75), 1.0))


def _arms(rng, allowed: tuple[str, ...]) -> tuple[Act, ...]:
    single = [a for a in allowed if a in ARM_ACTIONS]
    mode = rng.choice(("one", "two", "both", "clap"), p=(0.5, 0.2, 0.2, 0.1))
    if mode == "clap" and "clap" in allowed:
        return (_arm_act(rng, "clap", 0),)
    side = int(rng.choice((-1, 1)))
    if mode == "two" and len(single) > 1:
        a, b = rng.choice(len(single), 2, replace=False)
        first, second = _arm_act(rng, single[a], side), _arm_act(rng, single[b], -side)
        return (first, second)
    act = _arm_act(rng, single[int(rng.integers(len(single)))], 0 if mode == "both" else side)
    return (act,)


def _segment(rng, root_name: str) -> Segment:
    root = _root_act(rng, root_name)
    leg = backbone = None
    arms: tuple[Act, ...] = ()
    arm_p, arm_ok = _ARMS_OK[root_name]
    bb_p, bb_ok = _BACKBONE_OK.get(root_name, (0.0, ()))
    if root_name == "stand" and rng.random() < 0.5:
        leg = _leg_act(rng, LEG_ACTIONS[int(rng.integers(len(LEG_ACTIONS)))])
        arm_p, bb_p, bb_ok = 0.4, 0.15, ("look_around",)
    if bb_ok and rng.random() < bb_p:
        backbone = _backbone_act(rng, bb_ok[int(rng.integers(len(bb_ok)))])
    if rng.random() < arm_p or (root_name == "stand" and leg is None and backbone is None):
        arms = _arms(rng, arm_ok)
    return Segment(root, leg, backbone, arms)


def sample_segment(rng, root_name: str, *, allow_heldout: bool) -> Segment:
    """A random segment around ``root_name``; held-out pairs rejected unless allowed."""
    for _ in range(200):
        seg = _segment(rng, root_name)
        if allow_heldout or not seg.heldout_pairs():
            return seg
    return Segment(_root_act(rng, root_name))


def force_heldout(rng, pair: tuple[str, str]) -> Segment:
    """A segment that contains the held-out ``pair`` (for the test split)."""
    root_name = pair[0] if pair[0] in ROOT_ACTIONS else "stand"
    base = _segment(rng, root_name)
    leg, backbone, arms = base.leg, base.backbone, base.arms
    for fam in pair:
        if fam in LEG_ACTIONS:
            leg = _leg_act(rng, fam)
        elif fam in BACKBONE_ACTIONS:
            backbone = _backbone_act(rng, fam)
        elif fam in ARM_ACTIONS:
            arms = (_arm_act(rng, fam, int(rng.choice((-1, 0, 1)))),)
        elif fam in BIMANUAL_ACTIONS:
            arms = (_arm_act(rng, fam, 0),)
    if leg is not None and backbone is not None and backbone.name != "look_around":
        leg = None  # legs act only with a quiet back (same rule as _segment)
    return Segment(base.root, leg, backbone, arms)


def sample_clip(rng, *, heldout_rate: float = 0.08) -> ClipSpec:
    """A random clip of 1-3 segments; with ``heldout_rate`` one segment shows a held-out pair."""
    n = int(rng.choice((1, 2, 3), p=(0.45, 0.35, 0.2)))
    heldout_at = int(rng.integers(n)) if rng.random() < heldout_rate else -1
    segs: list[Segment] = []
    prev = None
    for k in range(n):
        if k == heldout_at:
            pair = HELDOUT_PAIRS[int(rng.integers(len(HELDOUT_PAIRS)))]
            seg = force_heldout(rng, pair)
        else:
            names = [r for r in ROOT_ACTIONS if r != prev and (r != "sit_down" or k == n - 1)]
            weights = np.array([2.0 if r in ("stand", "walk_forward") else 1.0 for r in names])
            name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
            seg = sample_segment(rng, name, allow_heldout=False)
        if seg.root.name == "sit_down" and k != n - 1:
            seg = sample_segment(rng, "stand", allow_heldout=False)
        segs.append(seg)
        prev = seg.root.name
    return ClipSpec(tuple(segs), text_seed=int(rng.integers(2**31)))


def redrawn(spec: ClipSpec, rng, key) -> ClipSpec:
    """The same clip with every action's parameters and timing window drawn afresh from ``rng``, keeping each action's
    family, side and ``key`` (what its caption says of it: ``parco.corpus.text.template_key``, e.g. slow / twice /
    around); an action whose key 200 draws miss keeps its parameters.  Structure and ``text_seed`` are unchanged."""
    def again(act: Act | None, draw) -> Act | None:
        if act is None:
            return None
        for _ in range(200):
            new = replace(draw(act), side=act.side)
            if key(new) == key(act):
                return new
        return act

    segs = tuple(Segment(again(seg.root, lambda x: _root_act(rng, x.name)),
                         again(seg.leg, lambda x: _leg_act(rng, x.name)),
                         again(seg.backbone, lambda x: _backbone_act(rng, x.name)),
                         tuple(again(arm, lambda x: _arm_act(rng, x.name, x.side)) for arm in seg.arms))
                 for seg in spec.segments)
    return ClipSpec(segs, spec.text_seed, spec.mirrored_from)


def heldout_document() -> dict:
    """The held-out composition list as written to ``heldout.json``."""
    return {
        "description": "Pairs of simultaneous action families (either side) kept out of train and val; "
                       "clips showing any pair are in test only.",
        "pairs": [list(p) for p in HELDOUT_PAIRS],
    }

