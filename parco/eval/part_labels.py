"""Per-part action labels of corpus clips: reading, frame targets, left/right mirroring.

The corpus writes, beside each clip's texts, the actions each body part performs and
when: part value (``"Root"``, ``"R_Arm"``, ...) → ``[{"action", "start", "end"}]`` with
times in seconds (a top-level ``"parts"`` wrapper and an ``"fps"`` entry are
accepted). A part may carry overlapping labels (a leg walks and kicks at once); a
part with no label is idle. ``labels_path`` finds the file for a clip name.

Directed actions carry the side in their name (``turn_left``, ``lean_right``);
``mirror_labels`` swaps both the parts (L_Arm ↔ R_Arm, L_Leg ↔ R_Leg) and those
suffixes, which is what a left/right-swapped prompt should produce.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from parco.errors import ParcoError
from parco.skeleton import PARTS, BodyPart

MIRROR_PART = {BodyPart.L_ARM.value: BodyPart.R_ARM.value, BodyPart.R_ARM.value: BodyPart.L_ARM.value,
               BodyPart.L_LEG.value: BodyPart.R_LEG.value, BodyPart.R_LEG.value: BodyPart.L_LEG.value}
LATERAL_PARTS = tuple(MIRROR_PART)
PART_VALUES = tuple(p.value for p in PARTS)


class LabelError(ParcoError):
    """A label file is missing or malformed."""


@dataclass(frozen=True)
class Interval:
    action: str
    start_s: float
    end_s: float


PartLabels = Mapping[str, tuple[Interval, ...]]  # part value -> intervals


def labels_path(root: str | Path, name: str) -> Path | None:
    """``labels/NAME.json`` (or ``part_labels/``, ``NAME.labels.json`` beside the texts) if present."""
    root = Path(root)
    for cand in (root / "labels" / f"{name}.json", root / "part_labels" / f"{name}.json",
                 root / "texts" / f"{name}.labels.json", root / "texts" / f"{name}.json"):
        if cand.is_file():
            return cand
    return None


def parse_labels(obj, where: str) -> dict[str, tuple[Interval, ...]]:
    parts = obj.get("parts", obj) if isinstance(obj, dict) else None
    if not isinstance(parts, dict):
        raise LabelError(f"{where}: expected an object part -> [{{action, start, end}}]")
    out: dict[str, tuple[Interval, ...]] = {p: () for p in PART_VALUES}
    for part, items in parts.items():
        if part not in out:
            continue  # other keys (fps, n_frames, text...) are metadata
        try:
            out[part] = tuple(Interval(str(i["action"]), float(i["start"]), float(i["end"])) for i in items)
        except (KeyError, TypeError, ValueError) as exc:
            raise LabelError(f"{where}: part {part}: malformed interval ({exc})") from None
    return out


def load_labels(path: str | Path) -> dict[str, tuple[Interval, ...]]:
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LabelError(f"{path}: cannot read labels ({exc})") from None
    return parse_labels(obj, str(path))


def slice_labels(labels: PartLabels, start_s: float, end_s: float) -> dict[str, tuple[Interval, ...]]:
    """Labels of the time window [start, end), shifted to start at 0 (for time-ranged captions)."""
    out = {}
    for part, ivs in labels.items():
        out[part] = tuple(Interval(i.action, max(i.start_s, start_s) - start_s, min(i.end_s, end_s) - start_s)
                          for i in ivs if i.end_s > start_s and i.start_s < end_s)
    return out


def _swap_side_word(action: str) -> str:
    return re.sub(r"_(left|right)$", lambda m: "_right" if m.group(1) == "left" else "_left", action)


def mirror_labels(labels: PartLabels) -> dict[str, tuple[Interval, ...]]:
    """Labels of the left/right mirror image: lateral parts swapped, ``_left``/``_right`` swapped."""
    return {MIRROR_PART.get(part, part): tuple(Interval(_swap_side_word(i.action), i.start_s, i.end_s) for i in ivs)
            for part, ivs in labels.items()}


def action_sets(labels: PartLabels, min_duration_s: float = 0.0) -> dict[str, frozenset[str]]:
    """Per part, the set of actions labelled for at least ``min_duration_s`` in total."""
    out = {}
    for part in PART_VALUES:
        total: dict[str, float] = {}
        for i in labels.get(part, ()):
            total[i.action] = total.get(i.action, 0.0) + max(i.end_s - i.start_s, 0.0)
        out[part] = frozenset(a for a, d in total.items() if d >= min_duration_s)
    return out


def frame_targets(labels: PartLabels, n_frames: int, fps: float, classes: Mapping[str, list[str]]) -> dict[str, np.ndarray]:
    """Per part, a (T, n_classes) 0/1 array: frame t is inside an interval of that action."""
    t = np.arange(n_frames) / fps
    out = {}
    for part, names in classes.items():
        y = np.zeros((n_frames, len(names)), np.float32)
        index = {a: k for k, a in enumerate(names)}
        for i in labels.get(part, ()):
            if i.action in index:
                y[(t >= i.start_s) & (t <= i.end_s), index[i.action]] = 1.0
        out[part] = y
    return out
