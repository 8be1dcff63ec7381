"""Part-control experiments: part accuracy on held-out prompts, left-right exchange.

Both use the per-part classifier (``part_classifier.py``) as the judge; a prompt's
expected per-part action sets come from the corpus labels of the clip it describes
(actions labelled for at least the classifier's minimum duration).

* **Part accuracy**: for each prompt, generate a motion and compare, part by part,
  the detected action set with the expected one (exact set match). Reported over all
  (prompt, part) pairs, over the parts with a labelled action ("active"), the
  fraction of prompts with all six parts right, and the recall of labelled actions.
  The same numbers on the real motions give the classifier's ceiling.
* **Left-right exchange** (paper §4, ten sentences there): prompts that name a side
  and whose labels change under mirroring; each is generated as written and with
  "left" and "right" exchanged. A pair succeeds when every side-dependent action is
  detected where the prompt puts it and not on the mirrored side, for both prompts.
  The lenient variant checks the swapped prompt only. The side-only variant ignores which
  action it is: the lateral parts (arms, legs) doing something beyond the root's
  locomotion must be the expected ones, for both prompts.

Held-out compositions: a clip is held out when two simultaneous labels form a pair
of ``heldout.json`` (families, i.e. labels without a ``_left``/``_right`` suffix).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from parco.eval.part_labels import (LATERAL_PARTS, PART_VALUES, PartLabels, labels_path, load_labels, mirror_labels,
                                    slice_labels)
from parco.eval.testset import load_test_items
from parco.text import swap_left_right

Generate = Callable[[Sequence[str], np.random.Generator], list]  # texts -> raw (T, D) features


@dataclass(frozen=True)
class LabelledClip:
    name: str
    motion: np.ndarray            # raw (T, D)
    texts: tuple[str, ...]
    labels: PartLabels
    heldout: bool


def _family(action: str) -> str:
    return re.sub(r"_(left|right)$", "", action)


def heldout_pairs(root: str | Path) -> list[tuple[str, str]]:
    """Pairs of action families listed under ``pairs`` in ``heldout.json`` (empty when absent)."""
    path = Path(root) / "heldout.json"
    if not path.is_file():
        return []
    doc = json.loads(path.read_text())
    return [(str(a), str(b)) for a, b in doc.get("pairs", [])] if isinstance(doc, dict) else []


def is_heldout(labels: PartLabels, pairs: Sequence[tuple[str, str]]) -> bool:
    ivs = [(_family(i.action), i.start_s, i.end_s) for part in labels.values() for i in part]
    for a, b in pairs:
        for fa, sa, ea in ivs:
            if fa != a:
                continue
            if any(fb == b and sb < ea and sa < eb for fb, sb, eb in ivs):
                return True
    return False


def load_labelled_clips(root: str | Path, split: str = "test", dataset: str = "humanml3d") -> list[LabelledClip]:
    """Items of ``split`` with labels (time-ranged captions get the labels of their window)."""
    root = Path(root)
    pairs = heldout_pairs(root)
    out = []
    for it in load_test_items(root, split, dataset):
        base, _, line = it.name.partition("#")
        path = labels_path(root, base)
        if path is None:
            continue
        labels = load_labels(path)
        raw_doc = json.loads(path.read_text(encoding="utf-8"))
        flagged = bool(raw_doc.get("heldout_pairs")) if isinstance(raw_doc, dict) else False
        if line:  # a time-ranged caption: cut its window out of the labels
            from parco.eval.testset import parse_caption_line
            raw = (root / "texts" / f"{base}.txt").read_text(encoding="utf-8").splitlines()[int(line) - 1]
            _, s, e = parse_caption_line(raw, str(path))
            labels = slice_labels(labels, s, e)
        out.append(LabelledClip(it.name, it.motion, tuple(c.text for c in it.captions), labels,
                                flagged or is_heldout(labels, pairs)))
    return out


def score_sets(pred: dict[str, frozenset], expected: dict[str, frozenset]) -> dict:
    parts = {p: pred.get(p, frozenset()) == expected.get(p, frozenset()) for p in PART_VALUES}
    active = [p for p in PART_VALUES if expected.get(p)]
    found = sum(len(expected[p] & pred.get(p, frozenset())) for p in active)
    return {"parts": parts, "active": {p: parts[p] for p in active}, "all_correct": all(parts.values()),
            "found": found, "labelled": sum(len(expected[p]) for p in active)}


def _aggregate(scores: list[dict]) -> dict:
    n_parts = sum(len(s["parts"]) for s in scores)
    n_active = sum(len(s["active"]) for s in scores)
    per_part = {p: float(np.mean([s["parts"][p] for s in scores])) for p in PART_VALUES} if scores else {}
    return {
        "prompts": len(scores),
        "part_accuracy": sum(sum(s["parts"].values()) for s in scores) / max(n_parts, 1),
        "active_part_accuracy": sum(sum(s["active"].values()) for s in scores) / max(n_active, 1),
        "prompt_accuracy": float(np.mean([s["all_correct"] for s in scores])) if scores else 0.0,
        "action_recall": sum(s["found"] for s in scores) / max(sum(s["labelled"] for s in scores), 1),
        "per_part": per_part,
    }


def part_accuracy(classifier, clips: Sequence[LabelledClip], generate: Generate | None, *,
                  all_texts: bool = True, max_prompts: int | None = None, seed: int = 0,
                  reconstruct: Callable[[np.ndarray], np.ndarray] | None = None, per_prompt: bool = False) -> dict:
    """Part accuracy of generated motions (``generate``) or, with ``generate=None``, of the real clips
    (passed through ``reconstruct`` when given, e.g. a VQ-VAE round trip: the tokeniser's ceiling).
    ``per_prompt``: also ``"per_prompt"``, one ``{"text", "parts": {part: right}, "extra": n}`` per prompt
    in prompt order (``extra``: detected actions the clip's labels do not have on that part)."""
    rng = np.random.default_rng(seed)
    prompts = [(c, t) for c in clips for t in (c.texts if all_texts else c.texts[:1])]
    if max_prompts is not None and len(prompts) > max_prompts:
        prompts = [prompts[i] for i in sorted(rng.choice(len(prompts), max_prompts, replace=False))]
    if generate is None:
        motions = [c.motion if reconstruct is None else reconstruct(c.motion) for c, _ in prompts]
    else:
        motions = generate([t for _, t in prompts], rng)
    scores, examples, rows = [], [], []
    for (clip, text), motion in zip(prompts, motions):
        pred, exp = classifier.predict(motion), classifier.expected(clip.labels)
        s = score_sets(pred, exp)
        scores.append(s)
        if per_prompt:
            rows.append({"text": text, "parts": s["parts"],
                         "extra": sum(len(pred.get(p, frozenset()) - exp.get(p, frozenset())) for p in PART_VALUES)})
        if len(examples) < 8 and not s["all_correct"]:
            examples.append({"text": text, "expected": {p: sorted(v) for p, v in exp.items() if v},
                             "detected": {p: sorted(v) for p, v in pred.items() if v}})
    return _aggregate(scores) | {"failures": examples} | ({"per_prompt": rows} if per_prompt else {})


def _side_dependent(exp: dict, exp_swap: dict) -> list[tuple[str, str]]:
    return [(p, a) for p in PART_VALUES for a in exp.get(p, ()) if a not in exp_swap.get(p, ())]


def _busy_lateral(sets: dict, root_actions: frozenset) -> frozenset:
    """Lateral parts with an action other than the root behaviour (legs share walk/turn labels)."""
    return frozenset(p for p in LATERAL_PARTS if sets.get(p, frozenset()) - root_actions)


def left_right_pool(root: str | Path, test: Sequence[LabelledClip], dataset: str = "humanml3d") -> list[LabelledClip]:
    """The clips the left-right exchange draws its prompts from: the test clips, plus the val clips when the
    dataset has a val split."""
    return list(test) + (load_labelled_clips(root, "val", dataset) if (Path(root) / "val.txt").is_file() else [])


def lr_candidates(classifier, clips: Sequence[LabelledClip]) -> list[tuple[str, LabelledClip]]:
    """(prompt, clip) pairs that name a side and whose expected actions change under mirroring."""
    out = []
    for c in clips:
        exp = classifier.expected(c.labels)
        if not _side_dependent(exp, classifier.expected(mirror_labels(c.labels))):
            continue
        out += [(t, c) for t in c.texts if re.search(r"\b(left|right)\b", t, re.IGNORECASE)]
    return out


def left_right_exchange(classifier, clips: Sequence[LabelledClip], generate: Generate | None, *,
                        n_prompts: int = 100, seed: int = 0) -> dict:
    """Success rate of the left-right exchange over ``n_prompts`` prompts (fewer if fewer qualify).

    With ``generate=None`` the real clip and its mirror-labelled version are not available
    as motions, so only generated motions can be judged; ``generate`` is required.
    """
    rng = np.random.default_rng(seed)
    cands = lr_candidates(classifier, clips)
    if len(cands) > n_prompts:
        cands = [cands[i] for i in sorted(rng.choice(len(cands), n_prompts, replace=False))]
    texts = [t for t, _ in cands]
    swapped = [swap_left_right(t) for t in texts]
    motions = generate(texts + swapped, rng) if cands else []
    strict = lenient = side = 0
    examples = []
    for k, (text, clip) in enumerate(cands):
        exp, exp_sw = classifier.expected(clip.labels), classifier.expected(mirror_labels(clip.labels))
        pred, pred_sw = classifier.predict(motions[k]), classifier.predict(motions[len(cands) + k])
        dep, dep_sw = _side_dependent(exp, exp_sw), _side_dependent(exp_sw, exp)
        ok_orig = all(a in pred[p] for p, a in dep) and not any(a in pred[p] for p, a in dep_sw)
        ok_swap = all(a in pred_sw[p] for p, a in dep_sw) and not any(a in pred_sw[p] for p, a in dep)
        strict += ok_orig and ok_swap
        lenient += ok_swap
        root, root_sw = exp.get("Root", frozenset()), exp_sw.get("Root", frozenset())
        side += (_busy_lateral(pred, root) == _busy_lateral(exp, root)
                 and _busy_lateral(pred_sw, root_sw) == _busy_lateral(exp_sw, root_sw))
        if len(examples) < 8 and not (ok_orig and ok_swap):
            examples.append({"text": text, "swapped": swapped[k], "needs": dep, "needs_swapped": dep_sw,
                             "detected": {p: sorted(v) for p, v in pred.items() if v},
                             "detected_swapped": {p: sorted(v) for p, v in pred_sw.items() if v}})
    n = max(len(cands), 1)
    return {"prompts": len(cands), "success": strict / n, "success_swapped_only": lenient / n,
            "success_side_only": side / n,
            "failures": examples}
