"""Where a checkpoint's generated FID comes from: FID split into its mean-shift and covariance terms, for
real motion, VQ-VAE reconstructions, generated motion at the length the model chooses, and generated motion
with its length fixed to the ground-truth crop's, all on the same draws of the test items in one run.

    python benchmarks/fid_breakdown.py --checkpoint default --dataset /tmp/emb/corpus --replications 2

A diagnostic beside ``parco eval`` (same evaluator, test items, crop rule and metric code). Each replication
draws every (caption, crop) first from its seed, so the ground truth is the same whichever ``--rows`` or sampling
flags are given (after the first pool it is not ``parco eval``'s, which interleaves draws and sampling).
Generated rows sample with the checkpoint's recommended guidance, stop rule and top-k (what ``parco run`` uses)
unless ``--guidance`` / ``--stop`` / ``--top-k`` / ``--temperature`` / ``--greedy`` say otherwise. FID is also given per
ground-truth length tercile, for the items of clips that show a held-out composition (``heldout.json``) apart
from the rest, and by the item's number of phases (``labels/NAME.json`` segments; time-ranged items, one phase cut
from a longer clip, apart), and within each third of the motion's own time (first / middle / last third of every
motion against the same third of the ground truth's: where in a motion the gap is; session 19 found guidance's cost
in the first third). If fixing the length removes most of the gap to
the VQ-VAE's FID, the model's length choice is what costs FID; if the gap stays, it is the motion itself.

Two more views of where the mean term comes from. By caption word: for each word carried by at least
``WORD_MIN_ITEMS`` items and at most ``WORD_MAX_SHARE`` of them (so not "a" or "the"), the share of the row's mean
term ``|mu_gen - mu_gt|^2`` that the items carrying it account for (``w_g (dmu_g . dmu) / |dmu|^2``, ``w_g`` their
share of the items, ``dmu_g`` their mean shift; shares of overlapping groups overlap) and that group's own mean shift.
By arm symmetry: on the items whose caption ``parco.text.arms_mirrored`` picks ("waves both hands", "claps"), the
median of ``parco.mirror.wrist_mirror_corr`` (1 = the wrists move as exact mirror images; session 17 found the
corpus's 0.99 against the model's 0.49 without ``--mirror-arms``).

``--other DIR`` adds the row "real (another corpus build)": real test motions of another build against this ground
truth, as many items as the others at most. Another seed (``parco corpus build DIR --clips 4000 --seed 11``): that
build's own items and captions, an independent real draw. A redraw of this corpus (the same ``--seed`` and
``--clips`` with ``--redraw 1``): the same items with the same captions (those drawn for the ground truth), their
motion drawn again by the corpus's generator; that is what a perfect text-to-motion model scores here, the floor for
the generated rows. The VQ-VAE row is paired with the ground truth motion by motion and sits below any such floor.
That floor knows each item: whether it is a whole clip or a phase cut from a longer one, and which clip. With
``--other-match caption`` each ground-truth item is paired instead with the redrawn motion of an item drawn among
all test items that carry the same caption text: a perfect model that knows only the caption (the sharper floor
where one caption text belongs to several items, e.g. a whole one-phase clip and a phase cut from a longer clip).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from parco.eval import metrics as M
from parco.eval import protocol as P
from parco.eval import sources as S
from parco.eval.corpus_evaluator import CorpusEvaluator, shipped_evaluator
from parco.eval.testset import MAX_MOTION_LEN, crop_motion, load_test_items
from parco.eval.threads import torch_threads
from parco.feature_layout import layout
from parco.mirror import wrist_mirror_corr
from parco.model_zoo import PromptError, Sampling, add_sampling_arguments
from parco.text import arms_mirrored

ROWS = ("real (second draw)", "VQ-VAE reconstruction", "generated (own length)", "generated (ground-truth length)",
        "real (another corpus build)")
PHASES = (1, 2, 3, 0)   # phase_counts: whole clips of 1-3 phases, then time-ranged items (0)
GROUPS = ("root_rot_vel", "root_lin_vel", "root_y", "ric", "rot6d", "vel", "contacts")
WORD_MIN_ITEMS, WORD_MAX_SHARE = 40, 0.3    # the caption words the mean term is split by (module doc)
WINDOW_MIN_FRAMES = 8                       # a third of a motion is at least this long (the whole motion if shorter)
_WORDS = re.compile(r"[a-z]+")


def mean_term_by_word(gt: np.ndarray, e: np.ndarray, texts) -> dict:
    """``{word: [items, share of the mean term, the group's own |dmu_g|^2]}`` for the words of the module doc;
    ``e`` is paired with ``gt`` item by item (same order as ``texts``)."""
    dmu = e.mean(0) - gt.mean(0)
    total = float(dmu @ dmu)
    words = [set(_WORDS.findall(t.lower())) for t in texts]
    count = Counter(w for ws in words for w in ws)
    out = {}
    for w, c in count.items():
        if c < WORD_MIN_ITEMS or c > WORD_MAX_SHARE * len(texts) or total <= 0:
            continue
        m = np.array([w in ws for ws in words])
        d = e[m].mean(0) - gt[m].mean(0)
        out[w] = [int(c), float(m.mean() * (d @ dmu) / total), float(d @ d)]
    return out


def pooled(motions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-channel mean and std over every frame, and std of the frame-to-frame change."""
    frames = np.concatenate([np.asarray(m, np.float64) for m in motions])
    steps = np.concatenate([np.diff(np.asarray(m, np.float64), axis=0) for m in motions if len(m) > 1])
    return frames.mean(0), frames.std(0), steps.std(0)


def feature_gaps(real_stats, other, dataset: str = "humanml3d") -> dict:
    """Per feature group of the raw features: mean shift in units of the real std (channel average), std
    ratio and frame-to-frame-change std ratio (roughness) against ``real_stats`` (``pooled`` of the real)."""
    (m0, s0, d0), (m1, s1, d1) = real_stats, pooled(other)
    lay, out = layout(dataset), {}
    for g in GROUPS:
        sl = getattr(lay, g)
        ok = s0[sl] > 1e-6
        out[g] = {"shift": float(np.mean(np.abs(m1[sl] - m0[sl])[ok] / s0[sl][ok])),
                  "std_ratio": float(np.mean(s1[sl][ok] / s0[sl][ok])),
                  "rough_ratio": float(np.mean(d1[sl][ok] / np.maximum(d0[sl][ok], 1e-9)))}
    return out


def fixed_length_generations(gen: S.CheckpointGenerator, texts, frames, rng) -> list[np.ndarray]:
    """One sample per text with exactly ``frames // 4`` tokens (grouped by length, batches of ``gen.batch``)."""
    out: list[np.ndarray | None] = [None] * len(texts)
    groups: dict[int, list[int]] = defaultdict(list)
    for i, n in enumerate(frames):
        groups[max(1, int(n) // 4)].append(i)
    for tokens in sorted(groups):
        idx = groups[tokens]
        for i, motion in zip(idx, gen.generate([texts[i] for i in idx], rng, tokens=tokens)):
            out[i] = motion
    return out  # type: ignore[return-value]


def heldout_clips(root) -> set[str]:
    """The test clips the corpus lists as showing a held-out composition (``heldout.json``; empty if absent)."""
    path = Path(root) / "heldout.json"
    if not path.is_file():
        return set()
    return set(json.loads(path.read_text(encoding="utf-8")).get("test_clips", []))


def phase_counts(root, items) -> dict[str, int]:
    """``{item name: phases}``: the segments ("then" clauses) of a whole-clip item's ``labels/NAME.json``, 0 for a
    time-ranged item (one segment cut from a longer clip, starting and ending mid-motion); empty without labels."""
    out, segments = {}, {}
    for it in items:
        clip, _, line = it.name.partition("#")
        if clip not in segments:           # one read per clip: its whole item and its time-ranged ones
            path = Path(root) / "labels" / f"{clip}.json"
            if not path.is_file():
                return {}
            segments[clip] = len(json.loads(path.read_text(encoding="utf-8"))["segments"])
        out[it.name] = 0 if line else segments[clip]
    return out


def thirds(motion: np.ndarray) -> list[np.ndarray]:
    """The first, middle and last third of ``motion`` (T, D) in its own time; a third shorter than
    ``WINDOW_MIN_FRAMES`` frames is widened to that many inside the motion (the whole motion when it is shorter)."""
    T = len(motion)
    out = []
    for k in range(3):
        s, e = round(k * T / 3), round((k + 1) * T / 3)
        if e - s < WINDOW_MIN_FRAMES:
            s = max(0, min(s, T - WINDOW_MIN_FRAMES))
            e = min(T, s + WINDOW_MIN_FRAMES)
        out.append(motion[s:e])
    return out


def draw_items(items, rng, batch: int = 32):
    """A shuffled whole number of batches of ``items``, each with its (caption, crop) drawn: picked, captions, crops."""
    order = rng.permutation(len(items))
    picked = [items[i] for i in order[:(len(items) // batch) * batch]]
    draws = [it.draw(rng) for it in picked]
    return picked, [d[0] for d in draws], [d[1] for d in draws]


REDRAW_SHARE = 0.9   # another build holding this share of the items (same name, same captions) is a redraw


def same_items(items, other_items) -> dict:
    """``{name: other item}`` for the items of ``items`` that ``other_items`` holds under the same name with the same
    caption texts (a ``--redraw`` build of the same corpus), empty for an unrelated build."""
    by_name = {it.name: it for it in other_items}
    return {it.name: by_name[it.name] for it in items if it.name in by_name
            and [c.text for c in by_name[it.name].captions] == [c.text for c in it.captions]}


def caption_twins(texts, other_items, rng) -> list:
    """For each caption text, an item drawn uniformly among the ``other_items`` that carry that caption text."""
    carriers = defaultdict(list)
    for it in other_items:
        for c in {c.text for c in it.captions}:
            carriers[c].append(it)
    return [carriers[t][rng.integers(len(carriers[t]))] for t in texts]


def replication(evaluator, items, vq: S.VQReconSource, gen: S.CheckpointGenerator, rep: int, seed: int,
                batch: int = 32, rows=ROWS, held: set[str] = frozenset(), other=None, phases=None,
                other_match: str = "item") -> dict:
    """``other``: (test items, held-out clips, phase counts) of another build of the corpus, for the last row (its own
    rng, so the ground truth does not depend on it); ``phases``: ``phase_counts`` of ``items`` (FID per count);
    ``other_match``: a redraw's twin of each ground-truth item is the same item ("item") or an item drawn among
    those carrying the same caption text ("caption")."""
    rng = np.random.default_rng(seed + rep)
    picked, captions, crops = draw_items(items, rng, batch)
    n = len(picked)
    texts = [c.text for c in captions]
    make = {ROWS[0]: lambda: S.RealSource()(captions, crops, picked, rng),
            ROWS[1]: lambda: vq(captions, crops, picked, rng),
            ROWS[2]: lambda: gen.generate(texts, rng),
            ROWS[3]: lambda: fixed_length_generations(gen, texts, [len(c) for c in crops], rng)}
    motions = {name: make[name]() for name in ROWS[:4] if name in rows}
    embed_texts = lambda cs: np.concatenate([evaluator.embed_texts(cs[s:s + batch])  # noqa: E731
                                             for s in range(0, len(cs), batch)])
    emb = lambda ms: np.concatenate([P.embed_raw(evaluator, ms[s:s + batch])  # noqa: E731
                                     for s in range(0, len(ms), batch)])
    text_emb = embed_texts(captions)
    gt, gt_stats = emb(crops), pooled(crops)
    by_third = lambda ms: [emb(list(w)) for w in zip(*(thirds(m) for m in ms))]  # noqa: E731  (each motion cut once)
    gt_thirds = by_third(crops)
    gt_frames = np.array([len(c) for c in crops], float)
    edges = np.quantile(gt_frames, [1 / 3, 2 / 3])
    third = np.digitize(gt_frames, edges, right=True)     # 0 / 1 / 2: the crop's length tercile
    # items of a clip that shows a held-out composition (its time-ranged segments included, which may show one
    # phase of it only): compositions the model never saw in training
    novel = np.array([it.name.split("#")[0] in held for it in picked])
    count = lambda its, ph: np.array([(ph or {}).get(it.name, -1) for it in its])  # noqa: E731  (-1: unknown)
    n_phases = count(picked, phases)
    out = {"ground truth": {"frames_mean": gt_frames.mean(), "frames_std": gt_frames.std(),
                            "tercile_edges": edges.tolist(), "tercile_sizes": np.bincount(third, minlength=3).tolist(),
                            "heldout_items": int(novel.sum()),
                            "phase_items": [int((n_phases == k).sum()) for k in PHASES]}}
    # per row: its motions, the text embeddings they are matched with, length terciles, held-out mask, phase counts,
    # caption texts
    per_row = {name: (ms, text_emb, third, novel, n_phases, texts) for name, ms in motions.items()}
    if other is not None and ROWS[4] in rows:
        # real motion of another build: a redraw's (the same captions) is what a perfect text-to-motion model
        # scores here, another seed's an independent real draw with its own caption mix
        o_items, o_held, o_phases = other
        o_rng = np.random.default_rng([seed + rep, 1])
        twins = same_items(picked, o_items)
        if len(twins) >= REDRAW_SHARE * n:   # a redraw (``--redraw``): the same items and captions, new motion
            keep = (len(twins) // batch) * batch
            o_picked = [twins[it.name] for it in picked if it.name in twins][:keep]
            o_captions = [c for it, c in zip(picked, captions) if it.name in twins][:keep]
            if other_match == "caption":
                o_picked = caption_twins([c.text for c in o_captions], o_items, o_rng)
            o_crops = [crop_motion(it.motion, o_rng) for it in o_picked]
        else:                       # another build: its own items, as many as the others at most
            o_picked, o_captions, o_crops = (x[:n] for x in draw_items(o_items, o_rng, batch))
        o_frames = np.array([len(c) for c in o_crops], float)
        per_row[ROWS[4]] = (o_crops, embed_texts(o_captions), np.digitize(o_frames, edges, right=True),
                            np.array([it.name.split("#")[0] in o_held for it in o_picked]), count(o_picked, o_phases),
                            [c.text for c in o_captions])
    for name, (ms, t_emb, e_third, e_novel, e_phases, e_texts) in per_row.items():
        e = emb(ms)
        e_mirrored = [arms_mirrored(t) for t in e_texts]       # the items the mirror coupling pairs
        mean_term, cov_term = M.fid_terms(gt, e)
        frames = np.array([min(len(m), MAX_MOTION_LEN) for m in ms], float)
        paired = name != ROWS[4]       # one motion per ground-truth item, in its order
        out[name] = {"fid": mean_term + cov_term, "mean_term": mean_term, "cov_term": cov_term,
                     "top1": float(M.r_precision(t_emb, e)[0]), "mm_dist": M.matching_score(t_emb, e),
                     "items": len(ms), "frames_mean": frames.mean(), "frames_std": frames.std(),
                     "frames_corr_gt": float(np.corrcoef(frames, gt_frames)[0, 1])
                     if paired and frames.std() > 0 else None,
                     "features": feature_gaps(gt_stats, ms, gen.dataset),
                     "fid_by_length": [M.fid(gt[third == k], e[e_third == k]) for k in range(3)],
                     "fid_by_third": [M.fid(g, x) for g, x in zip(gt_thirds, by_third(ms))],
                     "mirror_corr": float(np.nanmedian([wrist_mirror_corr(m, gen.dataset)
                                                        for m, on in zip(ms, e_mirrored) if on] or [np.nan])),
                     "mirror_items": int(sum(e_mirrored))}
        if paired:
            out[name]["mean_term_by_word"] = mean_term_by_word(gt, e, e_texts)
        if 2 <= novel.sum() <= len(novel) - 2 and 2 <= e_novel.sum() <= len(e_novel) - 2:
            out[name]["fid_heldout"] = [M.fid(gt[novel], e[e_novel]), M.fid(gt[~novel], e[~e_novel])]
        if all(min((n_phases == k).sum(), (e_phases == k).sum()) >= 2 for k in PHASES):
            out[name]["fid_by_phases"] = [M.fid(gt[n_phases == k], e[e_phases == k]) for k in PHASES]
    return out


def run(evaluator, items, vq: S.VQReconSource, gen: S.CheckpointGenerator, replications: int = 2,
        seed: int = 0, rows=ROWS, held: set[str] = frozenset(), other=None, phases=None,
        other_match: str = "item") -> list[dict]:
    reps = []
    for r in range(replications):
        t0 = time.time()
        reps.append(replication(evaluator, items, vq, gen, r, seed, rows=rows, held=held, other=other, phases=phases,
                                other_match=other_match))
        print(f"replication {r + 1}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    return reps


def table(reps: list[dict]) -> str:
    """The rows, each the mean of its replications."""
    lines = [f"ground-truth crops: {np.mean([x['ground truth']['frames_mean'] for x in reps]):.1f} ± "
             f"{np.mean([x['ground truth']['frames_std'] for x in reps]):.1f} frames (mean ± std)",
             f"{'row (mean of replications)':34s} {'FID':>8s} {'|dmu|^2':>8s} {'cov':>8s} {'top-1':>6s} "
             f"{'MM-Dist':>7s} {'frames':>13s} {'corr':>5s}"]
    for name in (r for r in ROWS if r in reps[0]):
        v = {k: np.mean([x[name][k] for x in reps if x[name][k] is not None] or [np.nan])
             for k in reps[0][name] if k not in ("features", "fid_by_length", "fid_by_third", "mean_term_by_word")}
        lines.append(f"{name:34s} {v['fid']:8.4f} {v['mean_term']:8.4f} {v['cov_term']:8.4f} {v['top1']:6.3f} "
                     f"{v['mm_dist']:7.3f} {v['frames_mean']:6.1f} ± {v['frames_std']:4.1f} "
                     f"{v['frames_corr_gt']:5.2f}")
    edges = np.mean([x["ground truth"]["tercile_edges"] for x in reps], axis=0)
    lines += ["", f"FID within the ground-truth crop's length tercile (<= {edges[0]:.0f} / <= {edges[1]:.0f} / longer "
              f"frames; about {np.mean([x['ground truth']['tercile_sizes'] for x in reps]):.0f} items each)"]
    for name in (r for r in ROWS if r in reps[0]):
        v = np.mean([x[name]["fid_by_length"] for x in reps], axis=0)
        lines.append(f"{name:34s} " + " ".join(f"{f:8.4f}" for f in v))
    lines += ["", "FID within the first / middle / last third of each motion's own time (against the same third of the "
              "ground truth's)"]
    for name in (r for r in ROWS if r in reps[0]):
        v = np.mean([x[name]["fid_by_third"] for x in reps], axis=0)
        lines.append(f"{name:34s} " + " ".join(f"{f:8.4f}" for f in v))
    if all("fid_heldout" in x[name] for x in reps for name in ROWS if name in x):
        lines += ["", f"FID on items of clips showing a held-out composition (about "
                  f"{np.mean([x['ground truth']['heldout_items'] for x in reps]):.0f}) / on the other items"]
        for name in (r for r in ROWS if r in reps[0]):
            v = np.mean([x[name]["fid_heldout"] for x in reps], axis=0)
            lines.append(f"{name:34s} {v[0]:8.4f} {v[1]:8.4f}")
    if all("fid_by_phases" in x[name] for x in reps for name in ROWS if name in x):
        sizes = np.mean([x["ground truth"]["phase_items"] for x in reps], axis=0)
        lines += ["", "FID by item: whole clips of 1 / 2 / 3 phases, one phase cut from a longer clip (about "
                  + " / ".join(f"{k:.0f}" for k in sizes) + " items)"]
        for name in (r for r in ROWS if r in reps[0]):
            v = np.mean([x[name]["fid_by_phases"] for x in reps], axis=0)
            lines.append(f"{name:34s} " + " ".join(f"{f:8.4f}" for f in v))
    first = next(r for r in ROWS if r in reps[0])
    lines += ["", f"arm symmetry on the items whose caption gives both arms the same action (about "
              f"{np.mean([x[first]['mirror_items'] for x in reps]):.0f}): median wrist mirror correlation "
              "(1 = mirror images)"]
    for name in (r for r in ROWS if r in reps[0]):
        lines.append(f"{name:34s} {np.nanmean([x[name]['mirror_corr'] for x in reps]):8.3f}")
    gen_row = next((r for r in (ROWS[2], ROWS[3], ROWS[1]) if r in reps[0]), None)
    if gen_row is not None:
        words = defaultdict(list)
        for x in reps:
            for w, v in x[gen_row]["mean_term_by_word"].items():
                words[w].append(v)
        top = sorted(words, key=lambda w: -np.mean([v[1] for v in words[w]]))[:10]
        lines += ["", f"{gen_row}: the caption words whose items hold most of its mean term (share of the mean term / "
                  "the group's own |dmu|^2; shares overlap)"]
        lines += [f"  {w:12s} {np.mean([v[0] for v in words[w]]):5.0f} items {np.mean([v[1] for v in words[w]]):6.2f} "
                  f"{np.mean([v[2] for v in words[w]]):8.4f}" for w in top]
    lines += ["", "raw features against the ground-truth crops, per group: mean shift (in real stds) / std ratio / "
              "frame-to-frame-change std ratio"]
    lines.append(f"{'row':34s} " + " ".join(f"{g:>17s}" for g in GROUPS))
    for name in (r for r in ROWS if r in reps[0]):
        cells = []
        for g in GROUPS:
            v = [np.mean([x[name]["features"][g][k] for x in reps]) for k in ("shift", "std_ratio", "rough_ratio")]
            cells.append(f"{v[0]:5.2f}/{v[1]:5.2f}/{v[2]:5.2f}")
        lines.append(f"{name:34s} " + " ".join(f"{c:>17s}" for c in cells))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="default")
    ap.add_argument("--dataset", required=True, help="corpus directory (HumanML3D layout) with a test split")
    ap.add_argument("--evaluator", default=None, help="corpus evaluator .safetensors (default: the shipped one)")
    ap.add_argument("--replications", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    add_sampling_arguments(ap)          # the generated rows' sampling, parco generate's flags and defaults
    ap.add_argument("--rows", default="real,vq,gen,gen-gt",
                    help="comma list of real, vq, gen (the model's length), gen-gt (ground-truth length), other "
                         "(needs --other)")
    ap.add_argument("--other", default=None, metavar="DIR",
                    help="another build of the corpus (another --seed, or this one with --redraw K: the same captions, "
                         "the motion drawn again): its real test motions are the row 'real (another corpus build)', "
                         "the score of a perfect generator on this many items; adds that row")
    ap.add_argument("--other-match", default="item", choices=("item", "caption"),
                    help="with a redraw as --other: pair each ground-truth item with its own redrawn item (item), or "
                         "with an item drawn among those that carry the same caption text (caption: a perfect "
                         "model that knows only the caption)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("-o", "--output", default=None, help="write the per-replication numbers as JSON")
    a = ap.parse_args(argv)
    keys = dict(zip(("real", "vq", "gen", "gen-gt", "other"), ROWS))
    if not a.rows or any(r not in keys for r in a.rows.split(",")):
        ap.error(f"--rows is {a.rows!r}; expected a comma list of {', '.join(keys)}")
    rows = tuple(keys[r] for r in a.rows.split(","))
    if a.other:
        rows = rows if ROWS[4] in rows else rows + (ROWS[4],)
        if not (Path(a.other) / "test.txt").is_file():
            ap.error(f"--other {a.other}: no test.txt there; expected a corpus directory (parco corpus build)")
    elif ROWS[4] in rows:
        ap.error("--rows names other, which needs --other DIR (another build of the corpus)")
    try:
        how = Sampling.from_args(a)
    except PromptError as exc:         # one line naming the flag
        ap.error(str(exc))
    with torch_threads(a.threads):
        bundle = S.load_bundle(a.checkpoint)
        evaluator = CorpusEvaluator.load(a.evaluator) if a.evaluator else shipped_evaluator()
        items = load_test_items(a.dataset, "test")
        vq = S.VQReconSource(bundle)
        gen = S.CheckpointGenerator(bundle, sampling=how, official=False)   # what parco run samples with
        held = heldout_clips(a.dataset)
        o_items = load_test_items(a.other, "test") if a.other else None
        if a.other_match == "caption" and (o_items is None
                                           or len(same_items(items, o_items)) < REDRAW_SHARE * len(items)):
            ap.error(f"--other-match caption needs --other DIR, a redraw of {a.dataset} (parco corpus build with its "
                     f"--seed and --clips and --redraw K); " + (f"{a.other} is not one" if a.other else "none given"))
        other = (o_items, heldout_clips(a.other), phase_counts(a.other, o_items)) if a.other else None
        print(f"{a.checkpoint}: sampling {gen.sampling.label() or 'official'}; "
              f"{len(items)} test items; evaluator {evaluator.name}; {a.replications} replications", flush=True)
        reps = run(evaluator, items, vq, gen, a.replications, a.seed, rows, held, other, phase_counts(a.dataset, items),
                   a.other_match)
    print(table(reps))
    if a.output:
        with open(a.output, "w") as f:
            json.dump({"checkpoint": a.checkpoint, "sampling": dataclasses.asdict(gen.sampling),
                       "rows": rows, "other_match": a.other_match, "replications": reps}, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
