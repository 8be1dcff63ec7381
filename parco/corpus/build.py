"""Build the procedural corpus in the HumanML3D directory layout.

``build_corpus(out_dir, clips=N, seed=S)`` writes::

    new_joints/NAME.npy       (T, 22, 3) float32 [m], y up, starts at the origin facing +z
    new_joint_vecs/NAME.npy   (T-1, 263) float32 = parco.features.encode(joints) (heading_wrap_fix)
    texts/NAME.txt            caption#lemma/POS ...#start#end  (0.0#0.0 = whole clip)
    labels/NAME.json          per-part actions with times [s], stance intervals [frames], composition
    Mean.npy, Std.npy         over the train split (HumanML3D convention: std averaged per feature group)
    train.txt val.txt test.txt train_val.txt all.txt
    heldout.json              held-out compositions and the test clips showing them
    corpus.json               build config and counts (written last: its presence marks a complete build)

Clip ``k`` of base ``b = k // 2`` is drawn from ``default_rng([seed, b])``: even clips are
``NNNNNN``, odd ones its left/right mirror ``MNNNNNN`` (same split). Deterministic for a
seed, independent of the number of worker processes. ``redraw=K`` (``--redraw K``) keeps every clip's spec, split
and captions and draws its motion again from ``default_rng([seed, b, 2, K])`` (``spec.redrawn``). Note: unlike
HumanML3D, whose ``new_joints`` are decoded from the features (T frames), ``new_joints`` here are the generator's
output, one frame longer than the features computed from them.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from parco.corpus import checks, text
from parco.corpus.render import FPS, Rendered, render
from parco.corpus.spec import ClipSpec, heldout_document, redrawn, sample_clip
from parco.data.layout import MIRROR_PREFIX
from parco.errors import ParcoError

MIN_FRAMES = 41   # joints; features get >= 40 frames (the official text-motion filter)
MAX_FRAMES = 200  # joints; 10 s at 20 fps, features < 200 frames


class CorpusError(ParcoError):
    """The corpus cannot be built or read (bad arguments, unwritable folder)."""


@dataclass(frozen=True)
class CorpusConfig:
    clips: int = 1000
    seed: int = 0
    heldout_rate: float = 0.08  # share of bases forced to show a held-out composition (test only)
    val_fraction: float = 0.05
    test_fraction: float = 0.15  # of the remaining bases (HumanML3D: about 80/5/15)
    features: bool = True
    # k > 0: the same clips, splits and caption texts with the motion drawn again (every action's parameters and
    # window from the stream [seed, base, 2, k], keeping what the captions say; ``spec.redrawn``): a second real
    # draw of motion for the same texts; 0: the corpus as drawn
    redraw: int = 0


@dataclass
class Clip:
    name: str
    split: str
    spec: ClipSpec
    rendered: Rendered
    captions: list[tuple[str, float, float]]

    def labels(self) -> dict:
        r = self.rendered
        return {
            "name": self.name, "fps": FPS, "frames": int(r.joints.shape[0]),
            "mirror_of": self.spec.mirrored_from,
            "segments": [{"start": round(a, 3), "end": round(b, 3),
                          "actions": sorted(_segment_actions(seg))} for seg, (a, b) in zip(self.spec.segments, r.segments)],
            "parts": r.labels,
            "contacts": checks.intervals_from_contacts(r.stance),
            "heldout_pairs": [list(p) for p in self.spec.heldout_pairs()],
            "split": self.split,
        }


def _segment_actions(seg) -> list[str]:
    acts = [seg.root, seg.leg, seg.backbone, *seg.arms]
    return [a.name for a in acts if a is not None]


def _fit_length(spec: ClipSpec) -> tuple[ClipSpec, Rendered]:
    """Render, dropping trailing segments past MAX_FRAMES and holding the end up to MIN_FRAMES."""
    while True:
        r = render(spec)
        if r.joints.shape[0] <= MAX_FRAMES or len(spec.segments) == 1:
            break
        spec = ClipSpec(spec.segments[:-1], spec.text_seed, spec.mirrored_from)
    n = r.joints.shape[0]
    if n > MAX_FRAMES:  # a single over-long segment: cannot happen with the spec ranges
        raise CorpusError(f"segment renders {n} frames > {MAX_FRAMES}")
    if n < MIN_FRAMES:
        pad = MIN_FRAMES - n
        r.joints = np.concatenate([r.joints, np.repeat(r.joints[-1:], pad, 0)])
        r.stance = np.concatenate([r.stance, np.repeat(r.stance[:, -1:], pad, 1)], 1)
        r.local_rotations = np.concatenate([r.local_rotations, np.repeat(r.local_rotations[-1:], pad, 0)])
        end = (MIN_FRAMES - 1) / FPS
        r.segments[-1] = (r.segments[-1][0], end)
        r.labels["Root"][-1]["end"] = round(end, 3)
    return spec, r


def _redraw(spec: ClipSpec, r: Rendered, rng, tries: int = 20) -> tuple[ClipSpec, Rendered]:
    """``spec`` with its motion drawn again (``redrawn``) until it renders with as many segments and the same caption
    texts (a longer draw may lose its last segment to MAX_FRAMES, and its caption with it); ``spec`` itself when no
    draw of ``tries`` does."""
    words = [c for c, _, _ in text.captions(spec, r.segments)]
    for _ in range(tries):
        new, rn = _fit_length(redrawn(spec, rng, text.template_key))
        if len(new.segments) == len(spec.segments) and [c for c, _, _ in text.captions(new, rn.segments)] == words:
            return new, rn
    return spec, r


def _split_of(cfg: CorpusConfig, base: int, spec: ClipSpec) -> str:
    if spec.heldout_pairs():
        return "test"
    u = np.random.default_rng([cfg.seed, base, 1]).random()
    return "val" if u < cfg.val_fraction else "test" if u < cfg.val_fraction + cfg.test_fraction else "train"


def make_base(cfg: CorpusConfig, base: int, with_mirror: bool = True) -> list[Clip]:
    """The clip of base ``base`` and (optionally) its mirror."""
    rng = np.random.default_rng([cfg.seed, base])
    spec, r = _fit_length(sample_clip(rng, heldout_rate=cfg.heldout_rate))
    split = _split_of(cfg, base, spec)
    if cfg.redraw:
        spec, r = _redraw(spec, r, np.random.default_rng([cfg.seed, base, 2, cfg.redraw]))
    name = f"{base:06d}"
    out = [Clip(name, split, spec, r, text.captions(spec, r.segments))]
    if with_mirror:
        m = spec.mirrored()
        m = ClipSpec(m.segments, m.text_seed, mirrored_from=name)
        m, rm = _fit_length(m)
        out.append(Clip(MIRROR_PREFIX + name, split, m, rm, text.captions(m, rm.segments)))
    return out


def _encode(joints: np.ndarray) -> np.ndarray:
    """The one place the corpus computes features (HumanML3D 263-d)."""
    from parco.features import encode
    return encode(joints, "humanml3d", heading_wrap_fix=True)


def _write_clip(root: Path, clip: Clip, features: bool) -> dict:
    joints = clip.rendered.joints.astype(np.float32)
    np.save(root / "new_joints" / f"{clip.name}.npy", joints)
    summary = {"name": clip.name, "split": clip.split, "frames": int(joints.shape[0])}
    if features:
        feats = _encode(joints)
        np.save(root / "new_joint_vecs" / f"{clip.name}.npy", feats)
        f64 = feats.astype(np.float64)
        summary["sum"], summary["sumsq"], summary["n"] = f64.sum(0), (f64 * f64).sum(0), f64.shape[0]
    lines = [text.caption_line(c, a, b) for c, a, b in clip.captions]
    (root / "texts" / f"{clip.name}.txt").write_text("\n".join(lines) + "\n")
    (root / "labels" / f"{clip.name}.json").write_text(json.dumps(clip.labels(), indent=1))
    summary["heldout"] = [list(p) for p in clip.spec.heldout_pairs()]
    return summary


def _work(args) -> list[dict]:
    cfg, root, bases, n_clips = args
    out = []
    for b in bases:
        for clip in make_base(cfg, b, with_mirror=2 * b + 1 < n_clips):
            out.append(_write_clip(Path(root), clip, cfg.features))
    return out


def feature_stats(total: np.ndarray, total_sq: np.ndarray, n: int, n_joints: int = 22) -> tuple[np.ndarray, np.ndarray]:
    """Mean and HumanML3D-style Std (per-dimension std averaged within each feature group)."""
    mean = total / n
    std = np.sqrt(np.maximum(total_sq / n - mean * mean, 0.0))
    j = n_joints
    edges = [0, 1, 3, 4, 4 + 3 * (j - 1), 4 + 9 * (j - 1), 4 + 9 * (j - 1) + 3 * j, len(mean)]
    for a, b in zip(edges[:-1], edges[1:]):
        std[a:b] = std[a:b].mean()
    return mean.astype(np.float32), np.maximum(std, 1e-6).astype(np.float32)


def write_split_lists(root: Path, splits: dict[str, list[str]], all_names: list[str]) -> None:
    """The layout's clip lists, one name a line: ``train/val/test.txt`` from ``splits``, ``train_val.txt``
    (train then val) and ``all.txt`` (``all_names``, in that order)."""
    lists = dict(splits) | {"train_val": splits["train"] + splits["val"], "all": all_names}
    for name, names in lists.items():
        (root / f"{name}.txt").write_text("".join(n + "\n" for n in names))


def build_corpus(out_dir, cfg: CorpusConfig, *, jobs: int | None = None, log=print) -> dict:
    """Write the corpus (see module docstring); returns the manifest."""
    if cfg.clips < 1:
        raise CorpusError(f"--clips must be >= 1, got {cfg.clips}")
    if cfg.redraw < 0:
        raise CorpusError(f"--redraw must be >= 0 (0 = the corpus as drawn, K > 0 = the K-th redraw), got {cfg.redraw}")
    root = Path(out_dir)
    if (root / "corpus.json").exists() or (root / "new_joints").exists():
        raise CorpusError(f"{root}: already holds a corpus; choose an empty or new folder")
    try:
        for sub in ("new_joints", "new_joint_vecs", "texts", "labels"):
            (root / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CorpusError(f"{root}: cannot create the corpus folders ({exc})") from None
    t0 = time.perf_counter()
    n_bases = (cfg.clips + 1) // 2
    jobs = max(1, min(jobs or min(2, os.cpu_count() or 1), n_bases))
    chunks = [list(range(k, n_bases, jobs * 4)) for k in range(jobs * 4)]
    tasks = [(cfg, str(root), c, cfg.clips) for c in chunks if c]
    if jobs == 1:
        results = [r for t in tasks for r in _work(t)]
    else:
        with get_context("spawn" if os.name == "nt" else "fork").Pool(jobs) as pool:
            results = [r for part in pool.map(_work, tasks) for r in part]
    results.sort(key=lambda r: (r["name"].lstrip("M"), r["name"]))
    splits = {s: [r["name"] for r in results if r["split"] == s] for s in ("train", "val", "test")}
    write_split_lists(root, splits, [r["name"] for r in results])
    if cfg.features:
        train = [r for r in results if r["split"] == "train"] or results
        mean, std = feature_stats(sum(r["sum"] for r in train), sum(r["sumsq"] for r in train),
                                  sum(r["n"] for r in train))
        np.save(root / "Mean.npy", mean)
        np.save(root / "Std.npy", std)
    held = heldout_document()
    held["test_clips"] = [r["name"] for r in results if r["heldout"]]
    (root / "heldout.json").write_text(json.dumps(held, indent=1))
    elapsed = time.perf_counter() - t0
    manifest = {"schema": "ParcoCorpus/1", "config": asdict(cfg), "clips": len(results),
                "splits": {s: len(v) for s, v in splits.items()}, "frames": int(sum(r["frames"] for r in results)),
                "fps": FPS, "build_seconds": round(elapsed, 2), "jobs": jobs}
    (root / "corpus.json").write_text(json.dumps(manifest, indent=1))
    log(f"wrote {len(results)} clips ({manifest['splits']}) to {root} in {elapsed:.1f} s with {jobs} process(es)")
    return manifest
