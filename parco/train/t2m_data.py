"""Stage-2 training data: the official construction of (input, target) token batches.

Per sample (reference §4.5), from the (P, L) code ids of one motion:

1. with probability ``drop_p`` = 1/3 drop one token, the first or the last (50/50),
   from all P parts together;
2. keep at most ``block_size - 1`` codes (so End always fits), append End (= K),
   pad with Pad (= K + 1) to ``block_size`` = 51 -> the target, (P, 51);
3. the input is the first 50 ids of the target with each id kept with probability
   ``pkeep`` = 0.4 and otherwise replaced by Mask (= K + 2), drawn independently per
   part and position (the code's "masked part modelling").

An option, not in the paper: ``self_feed`` (``parco train t2m --self-feed``, scheduled sampling) replaces some codes of
the clean input by the model's own draws before step 3's corruption.

The loss is per part a cross-entropy over the 51 positions ignoring Pad, averaged
per sample over its non-pad positions, then over the batch, then summed over parts.
All randomness comes from the ``numpy.random.Generator`` passed in, so a training
step is reproducible from (seed, step) alone, which is what makes resume exact.

Which items make a batch (``item_picker``): the official draw is uniform over items (one per
time-ranged caption plus one per clip), so short single-caption segments dominate; ``"tokens"``
draws an item in proportion to its code count instead (a project option: long multi-phase clips
are seen as often as their share of the motion).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


SAMPLE_WEIGHTS = ("uniform", "tokens")


def item_picker(lengths, weight: str = "uniform"):
    """``pick(rng, n)`` -> n item indices drawn with replacement: ``"uniform"`` (official; the same
    draws as ``rng.integers(0, len(lengths), n)``) or ``"tokens"`` (P(item) proportional to its
    code count ``lengths[i]``)."""
    if weight not in SAMPLE_WEIGHTS:
        raise ValueError(f"sample weight {weight!r}; expected one of {', '.join(SAMPLE_WEIGHTS)}")
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.ndim != 1 or len(lengths) == 0 or (lengths <= 0).any():
        raise ValueError("item_picker needs one positive length per item")
    if weight == "uniform":
        return lambda rng, n: rng.integers(0, len(lengths), size=n)
    cdf = np.cumsum(lengths)
    cdf /= cdf[-1]
    return lambda rng, n: np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(lengths) - 1)


@dataclass(frozen=True)
class Vocab:
    """Token ids of one part's vocabulary: codes 0..K-1, End K, Pad K+1, Mask K+2."""

    codebook_size: int

    @property
    def end(self) -> int:
        return self.codebook_size

    @property
    def pad(self) -> int:
        return self.codebook_size + 1

    @property
    def mask(self) -> int:
        return self.codebook_size + 2


def build_target(codes: np.ndarray, vocab: Vocab, block_size: int = 51) -> np.ndarray:
    """(P, L) codes -> (P, block_size) int64: codes[:block_size-1], End, Pad..."""
    codes = np.asarray(codes, dtype=np.int64)[:, :block_size - 1]
    P, L = codes.shape
    out = np.full((P, block_size), vocab.pad, dtype=np.int64)
    out[:, :L] = codes
    out[:, L] = vocab.end
    return out


def drop_edge_token(codes: np.ndarray, rng: np.random.Generator, drop_p: float = 1 / 3) -> np.ndarray:
    """With probability ``drop_p`` drop the first or the last token of all parts (never below 1 token)."""
    if codes.shape[1] > 1 and rng.random() < drop_p:
        return codes[:, 1:] if rng.random() < 0.5 else codes[:, :-1]
    return codes


def make_batch(samples: list[np.ndarray], rng: np.random.Generator, vocab: Vocab, *, block_size: int = 51,
               drop_p: float = 1 / 3, pkeep: float = 0.4, trim: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """List of (P, L_i) code arrays -> (input (B, P, block_size-1), target (B, P, block_size)), int64.

    ``drop_p=0, pkeep=1`` gives the clean teacher-forcing batch used for validation.
    ``trim=True`` drops trailing positions whose target is Pad in every sample (input
    ``(B, P, n-1)``, target ``(B, P, n)``): with causal attention and Pad ignored by the
    loss, the loss and its gradients are unchanged, and the step costs less.
    """
    tgt = np.stack([build_target(drop_edge_token(s, rng, drop_p), vocab, block_size) for s in samples])
    inp = mask_inputs(tgt[:, :, :-1].copy(), rng, vocab, pkeep)
    if trim:
        n = int((tgt != vocab.pad).any(axis=(0, 1)).nonzero()[0].max()) + 1
        inp, tgt = inp[:, :, :n - 1], tgt[:, :, :n]
    return torch.from_numpy(np.ascontiguousarray(inp)), torch.from_numpy(np.ascontiguousarray(tgt))


def mask_inputs(inp: np.ndarray, rng: np.random.Generator, vocab: Vocab, pkeep: float) -> np.ndarray:
    """Keep each input id with probability ``pkeep``, else Mask (independent per sample, part and
    position); ``inp`` is changed in place and returned. ``pkeep >= 1`` draws nothing."""
    if pkeep < 1.0:
        inp[rng.random(inp.shape) >= pkeep] = vocab.mask
    return inp


def self_feed(inp: np.ndarray, logits: torch.Tensor, rng: np.random.Generator, vocab: Vocab, p: float,
              top_k: int = 0) -> np.ndarray:
    """Parallel scheduled sampling (a project option, not in the paper): each code of the clean
    teacher-forcing input is replaced, with probability ``p``, by a code drawn from the model's own
    prediction for that position, so training sees the kind of wrong context sampling feeds back.

    Args:
        inp: (B, P, T) int64 clean input ids (codes, End, Pad); not changed.
        logits: (B, P, >= T, K+1) the model's logits for this input (position t predicts input id t).
        rng: the step's generator (the draws are inverse-CDF on its uniforms, so a step is reproducible).
        p: replacement probability per code (End and Pad are never replaced).
        top_k: draw among the ``top_k`` most likely codes (0: all K codes); End is never drawn.
    Returns:
        (B, P, T) int64, a new array.
    """
    K = vocab.codebook_size
    u = rng.random(inp.shape)                                  # one uniform per position, then the swap draws
    swap = (rng.random(inp.shape) < p) & (inp < K)
    out = inp.astype(np.int64)
    if swap.any():   # only the swapped positions' distributions (batch 64, 512 codes, p 0.3: 120 -> 28 ms)
        scores = logits[:, :, :inp.shape[2], :K].detach()[torch.from_numpy(swap).to(logits.device)].float()
        if 0 < top_k < K:
            kth = scores.topk(top_k, dim=-1).values[..., -1:]
            scores = scores.masked_fill(scores < kth, float("-inf"))
        cdf = scores.softmax(-1).cumsum(-1).cpu().numpy()      # (n swapped, K)
        out[swap] = np.minimum((cdf < u[swap][:, None] * cdf[:, -1:]).sum(-1), K - 1)
    return out


def t2m_loss(logits: torch.Tensor, target: torch.Tensor, pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Official stage-2 loss.

    Args:
        logits: (B, P, T, K+1) float.
        target: (B, P, T) int64 with Pad = ``pad_id`` ignored.
    Returns:
        (total loss (), per-part losses (P,)), total = per-part losses summed.
    """
    B, P, T, V = logits.shape
    ce = F.cross_entropy(logits.reshape(-1, V).float(), target.reshape(-1), ignore_index=pad_id,
                         reduction="none").view(B, P, T)
    valid = (target != pad_id).to(ce.dtype)
    per_sample = ce.sum(-1) / valid.sum(-1).clamp_min(1.0)  # (B, P)
    per_part = per_sample.mean(0)
    return per_part.sum(), per_part


def token_accuracy(logits: torch.Tensor, target: torch.Tensor, pad_id: int) -> float:
    """Teacher-forced argmax accuracy over non-pad target positions, all parts."""
    valid = target != pad_id
    hit = (logits.argmax(-1) == target) & valid
    return float(hit.sum()) / max(int(valid.sum()), 1)
