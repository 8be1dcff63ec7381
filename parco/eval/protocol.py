"""One evaluation run of the T2M protocol: replications over the test set (``parco.md`` §6.3).

Two small interfaces meet here:

* an **evaluator** (``Evaluator``): the official T2M networks (``t2m_evaluator.py``)
  or the project's corpus evaluator (``corpus_evaluator.py``); it embeds captions
  and normalised, zero-padded motions at given lengths;
* a **motion source** (``MotionSource``): what is evaluated — real motion (an
  independent crop of the same clip, the paper's "Real motion" row), VQ-VAE
  reconstructions of the ground-truth crop, or a text-to-motion model
  (``sources.py``). Sources return raw (un-normalised) features.

Per replication: shuffle the items, batches of 32 (drop last), one draw per item
(random caption, random crop); embed text, ground truth and the source's motion;
R-precision per batch, MM-Dist, FID over the pass, Diversity (300 pairs). In the
first ``mm_replications`` replications every text also gets ``mm_generations``
generations for MModality (other metrics use generation 0). Numpy draws come from
``default_rng(seed + replication)``; the official code leaves numpy unseeded.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from parco.eval import metrics as M
from parco.eval.testset import MAX_MOTION_LEN, UNIT_LEN, Caption, TestItem

SCHEMA = "EvalReport/1"
METRIC_NAMES = ("top1", "top2", "top3", "fid", "mm_dist", "diversity", "mmodality")


class Evaluator(Protocol):
    """Embeds captions and motions into one space; ``mean``/``std`` normalise raw features."""

    name: str
    mean: np.ndarray  # (D,)
    std: np.ndarray   # (D,)

    def embed_texts(self, captions: Sequence[Caption]) -> np.ndarray: ...          # (B, E)

    def embed_motions(self, motions: np.ndarray, lengths: np.ndarray) -> np.ndarray: ...  # (B,196,D),(B,) -> (B,E)


class MotionSource(Protocol):
    """Produces raw (T_i, D) motions for a batch: one per (caption, ground-truth crop, item)."""

    name: str

    def __call__(self, captions: Sequence[Caption], crops: Sequence[np.ndarray], items: Sequence[TestItem],
                 rng: np.random.Generator) -> list[np.ndarray]: ...


@dataclass(frozen=True)
class ProtocolConfig:
    """Knobs of the protocol; defaults are the official values."""

    replications: int = 20          # official: 20
    mm_replications: int = 5        # official: MModality only in the first 5
    mm_generations: int = M.MMODALITY_GENERATIONS
    mm_max_texts: int | None = None  # None = every text (official); a cap trades accuracy for time
    batch_size: int = M.POOL_SIZE
    seed: int = 0


@dataclass
class EvalReport:
    """Per-replication metrics of the source ("generated") and of the ground truth."""

    evaluator: str
    source: str
    config: ProtocolConfig
    n_items: int
    per_replication: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def summary(self, which: str = "gen") -> dict[str, M.Interval]:
        out = {}
        for name in METRIC_NAMES:
            vals = [r[which][name] for r in self.per_replication if r[which].get(name) is not None]
            if vals:
                out[name] = M.summarise(vals)
        return out

    def to_dict(self) -> dict:
        return {
            "schema": SCHEMA, "evaluator": self.evaluator, "source": self.source, "n_items": self.n_items,
            "config": self.config.__dict__, "notes": self.notes,
            "metrics": {k: v.to_dict() for k, v in self.summary("gen").items()},
            "ground_truth": {k: v.to_dict() for k, v in self.summary("gt").items()},
            "per_replication": self.per_replication,
        }


def pad_batch(motions: Sequence[np.ndarray], mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalise raw (T_i, D) motions and zero-pad to (B, 196, D); lengths min(T_i, 196), at least 4."""
    out = np.zeros((len(motions), MAX_MOTION_LEN, len(mean)), dtype=np.float32)
    lengths = np.zeros(len(motions), dtype=np.int64)
    for i, m in enumerate(motions):
        n = min(len(m), MAX_MOTION_LEN)
        out[i, :n] = (np.asarray(m[:n], dtype=np.float32) - mean) / std
        lengths[i] = max(n, UNIT_LEN)
    return out, lengths


def embed_raw(evaluator: Evaluator, motions: Sequence[np.ndarray]) -> np.ndarray:
    """Evaluator embeddings (B, E) of raw (T_i, D) motions (cropped to 196 frames, normalised, padded)."""
    padded, lengths = pad_batch(motions, evaluator.mean, evaluator.std)
    return evaluator.embed_motions(padded, lengths)


def _pass_metrics(text: np.ndarray, motion: np.ndarray, rng: np.random.Generator, n_div: int,
                  real: np.ndarray | None = None) -> dict:
    top = M.r_precision(text, motion)
    out = {"top1": float(top[0]), "top2": float(top[1]), "top3": float(top[2]),
           "mm_dist": M.matching_score(text, motion), "diversity": M.diversity(motion, n_div, rng)}
    out["fid"] = M.fid(real, motion) if real is not None else None
    return out


def run_replication(evaluator: Evaluator, items: Sequence[TestItem], source: MotionSource, rep: int,
                    cfg: ProtocolConfig, progress: Callable[[str], None] | None = None) -> dict:
    """Metrics of one replication: ``{"gt": {...}, "gen": {...}}``."""
    rng = np.random.default_rng(cfg.seed + rep)
    order = rng.permutation(len(items))
    n_batches = len(items) // cfg.batch_size
    with_mm = rep < cfg.mm_replications
    texts, gts, gens, mm = [], [], [], []
    mm_left = cfg.mm_max_texts if cfg.mm_max_texts is not None else len(items)
    for b in range(n_batches):
        batch = [items[i] for i in order[b * cfg.batch_size:(b + 1) * cfg.batch_size]]
        draws = [it.draw(rng) for it in batch]
        captions, crops = [d[0] for d in draws], [d[1] for d in draws]
        texts.append(evaluator.embed_texts(captions))
        gts.append(embed_raw(evaluator, crops))
        gens.append(embed_raw(evaluator, source(captions, crops, batch, rng)))
        if with_mm and mm_left > 0:
            k = min(mm_left, len(batch))
            reps = [gens[-1][:k]]
            for _ in range(cfg.mm_generations - 1):
                reps.append(embed_raw(evaluator, source(captions[:k], crops[:k], batch[:k], rng)))
            mm.append(np.stack(reps, axis=1))  # (k, generations, E)
            mm_left -= k
        if progress:
            progress(f"replication {rep + 1}/{cfg.replications}: batch {b + 1}/{n_batches}")
    text, gt, gen = np.concatenate(texts), np.concatenate(gts), np.concatenate(gens)
    n_div = min(M.DIVERSITY_PAIRS, len(gt))
    result = {"gt": _pass_metrics(text, gt, rng, n_div), "gen": _pass_metrics(text, gen, rng, n_div, real=gt)}
    result["gt"]["mmodality"] = None
    n_mm = min(M.MMODALITY_PAIRS, cfg.mm_generations - 1)
    result["gen"]["mmodality"] = M.multimodality(np.concatenate(mm), n_mm, rng) if mm and n_mm >= 1 else None
    return result


def evaluate(evaluator: Evaluator, items: Sequence[TestItem], source: MotionSource,
             cfg: ProtocolConfig = ProtocolConfig(), progress: Callable[[str], None] | None = None) -> EvalReport:
    """Run ``cfg.replications`` replications and collect an ``EvalReport``."""
    if len(items) < cfg.batch_size:
        raise M.MetricError(f"the test set has {len(items)} items; R-precision needs at least one pool of "
                            f"{cfg.batch_size}")
    report = EvalReport(evaluator.name, source.name, cfg, len(items))
    n_used = (len(items) // cfg.batch_size) * cfg.batch_size
    if n_used <= M.DIVERSITY_PAIRS:
        report.notes.append(f"only {n_used} samples per pass: Diversity uses {n_used} pairs instead of "
                            f"{M.DIVERSITY_PAIRS} (the official code needs more than 300)")
    if cfg.mm_generations != M.MMODALITY_GENERATIONS or cfg.mm_max_texts is not None:
        report.notes.append(f"MModality with {cfg.mm_generations} generations per text"
                            f"{'' if cfg.mm_max_texts is None else f' on the first {cfg.mm_max_texts} texts'}"
                            f" (official: 30 per text, every text)")
    for rep in range(cfg.replications):
        report.per_replication.append(run_replication(evaluator, items, source, rep, cfg, progress))
    return report


def format_table(rows: Sequence[tuple[str, dict[str, M.Interval]]]) -> str:
    """The paper's table: Methods | Top-1 Top-2 Top-3 | FID | MM-Dist | Diversity | MModality."""
    head = ("Methods", "Top-1", "Top-2", "Top-3", "FID", "MM-Dist", "Diversity", "MModality")
    width = max([len(head[0])] + [len(label) for label, _ in rows])
    lines = [" | ".join([f"{head[0]:<{width}}"] + [f"{h:>13}" for h in head[1:]])]
    for label, summ in rows:
        cells = [format(summ[k], ".3f") if k in summ else "-" for k in METRIC_NAMES]
        lines.append(" | ".join([f"{label:<{width}}"] + [f"{c:>13}" for c in cells]))
    return "\n".join(lines)
