"""A contrastive text/motion evaluator trained on the embedded corpus (offline stand-in for T2M).

The official T2M evaluator is trained on HumanML3D and knows nothing about the
corpus, so the project trains its own pair of encoders with the same roles and the
same input conventions (normalised features zero-padded to 196 frames, true
lengths, one step per 4 frames):

* text: word embedding over the corpus vocabulary (lower-case words; unknown → ``<unk>``)
  → BiGRU → Linear; independent of the generator's MiniLM text encoder, and word
  level, so "left" and "right" are different inputs;
* motion: two Conv1d(k4, s2) + LeakyReLU (T → T/4) → BiGRU over the T/4 steps → Linear.

Both outputs are L2-normalised (distances lie in [0, 2]). Training: symmetric
InfoNCE with a learned temperature on batches of (random caption, random crop)
draws from the train split, the same draw rule as evaluation; in-batch pairs with
the identical caption are not treated as negatives. The checkpoint (safetensors)
holds the weights, the config, the vocabulary and the feature statistics.
"""
from __future__ import annotations

import json
import math
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from torch.nn.utils.rnn import pack_padded_sequence

from parco.errors import ParcoError
from parco.eval.threads import torch_threads
from parco.eval.weights import load_weights, save_weights
from parco.eval.protocol import pad_batch
from parco.eval.testset import UNIT_LEN, Caption, TestItem

SCHEMA = "CorpusEvaluator/1"
PAD, UNK = "<pad>", "<unk>"
MAX_WORDS = 40  # longer captions are cropped (corpus captions are far shorter)


def words_of(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())[:MAX_WORDS] or [UNK]


@dataclass(frozen=True)
class CorpusEvaluatorConfig:
    feature_dim: int = 263
    vocab_size: int = 2
    word_dim: int = 64       # small corpus vocabulary: 64-d words suffice
    hidden: int = 128        # GRU width of both encoders and conv width of the motion encoder
    emb_dim: int = 128       # co-embedding size


def _pack_gru(gru: nn.GRU, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    packed = pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
    _, last = gru(packed)                     # (2, B, H) in input order
    return torch.cat([last[0], last[1]], dim=-1)


class CorpusEvaluatorNet(nn.Module):
    def __init__(self, cfg: CorpusEvaluatorConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        self.word_emb = nn.Embedding(cfg.vocab_size, cfg.word_dim, padding_idx=0)
        self.text_gru = nn.GRU(cfg.word_dim, h, batch_first=True, bidirectional=True)
        self.text_out = nn.Linear(2 * h, cfg.emb_dim)
        self.movement = nn.Sequential(nn.Conv1d(cfg.feature_dim, h, 4, 2, 1), nn.LeakyReLU(0.2),
                                      nn.Conv1d(h, h, 4, 2, 1), nn.LeakyReLU(0.2))
        self.motion_gru = nn.GRU(h, h, batch_first=True, bidirectional=True)
        self.motion_out = nn.Linear(2 * h, cfg.emb_dim)
        self.log_temp = nn.Parameter(torch.tensor(math.log(0.07)))

    def text(self, ids: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """(B, W) word ids, (B,) lengths → (B, E) unit vectors."""
        return F.normalize(self.text_out(_pack_gru(self.text_gru, self.word_emb(ids), lengths)), dim=-1)

    def motion(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """(B, T, D) normalised, zero-padded motion, (B,) frame lengths → (B, E) unit vectors."""
        steps = (lengths // UNIT_LEN).clamp(min=1, max=x.shape[1] // UNIT_LEN)
        h = self.movement(x.transpose(1, 2)).transpose(1, 2)   # (B, T/4, H)
        return F.normalize(self.motion_out(_pack_gru(self.motion_gru, h, steps)), dim=-1)


class CorpusEvaluator:
    """``protocol.Evaluator`` over a trained ``CorpusEvaluatorNet``."""

    def __init__(self, net: CorpusEvaluatorNet, vocab: Sequence[str], mean: np.ndarray, std: np.ndarray,
                 name: str = "corpus"):
        self.net, self.name = net.eval(), name
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)

    def encode_words(self, captions: Sequence[Caption]) -> tuple[torch.Tensor, torch.Tensor]:
        seqs = [[self.index.get(w, 1) for w in words_of(c.text)] for c in captions]
        ids = torch.zeros(len(seqs), max(map(len, seqs)), dtype=torch.long)
        for i, s in enumerate(seqs):
            ids[i, :len(s)] = torch.tensor(s)
        return ids, torch.tensor([len(s) for s in seqs])

    @torch.no_grad()
    def embed_texts(self, captions: Sequence[Caption]) -> np.ndarray:
        return self.net.text(*self.encode_words(captions)).numpy().astype(np.float64)

    @torch.no_grad()
    def embed_motions(self, motions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(motions, np.float32))
        return self.net.motion(x, torch.as_tensor(np.asarray(lengths))).numpy().astype(np.float64)

    def text_match(self, text: str, motions: Sequence[np.ndarray]) -> np.ndarray:
        """Cosine similarity (the embeddings are unit vectors) of ``text`` with each raw (T_i, D) motion:
        how well the evaluator thinks each motion shows the text (used to rank a prompt's candidates)."""
        if not motions:
            return np.zeros(0)
        padded, lengths = pad_batch(motions, self.mean, self.std)
        return self.embed_motions(padded, lengths) @ self.embed_texts([Caption(text, ())])[0]

    # --- persistence ---------------------------------------------------------------------------
    def save(self, path: str | Path, extra: dict | None = None) -> None:
        save_weights(path, self.net, self.mean, self.std,
                     {"schema": SCHEMA, "config": json.dumps(asdict(self.net.cfg)), "vocab": json.dumps(self.vocab),
                      "name": self.name, "extra": json.dumps(extra or {})})

    @classmethod
    def load(cls, path: str | Path) -> "CorpusEvaluator":
        tensors, mean, std, meta = load_weights(
            path, SCHEMA, f"corpus evaluator not found; train one with "
                          f"`parco eval --train-evaluator DATASET -o {Path(path).name}`")
        net = CorpusEvaluatorNet(CorpusEvaluatorConfig(**json.loads(meta["config"])))
        net.load_state_dict(tensors, strict=True)
        return cls(net, json.loads(meta["vocab"]), mean, std, meta.get("name", "corpus"))


_SHIPPED: list = []


def shipped_evaluator() -> CorpusEvaluator:
    """The corpus evaluator shipped in ``parco/eval/assets`` (loaded once per process)."""
    if not _SHIPPED:
        from parco.eval.assets import DEFAULT_EVALUATOR

        _SHIPPED.append(CorpusEvaluator.load(DEFAULT_EVALUATOR))
    return _SHIPPED[0]


def build_vocab(items: Sequence[TestItem], min_count: int = 1) -> list[str]:
    counts: dict[str, int] = {}
    for it in items:
        for c in it.captions:
            for w in words_of(c.text):
                counts[w] = counts.get(w, 0) + 1
    return [PAD, UNK] + sorted(w for w, n in counts.items() if n >= min_count and w != UNK)


def _draw_batch(items, idx, rng):
    draws = [items[i].draw(rng) for i in idx]
    return [d[0] for d in draws], [d[1] for d in draws]


def train_corpus_evaluator(items: Sequence[TestItem], mean: np.ndarray, std: np.ndarray, *,
                           steps: int = 1500, batch: int = 64, lr: float = 2e-3, seed: int = 0,
                           max_seconds: float | None = None, threads: int | None = 1,
                           log: Callable[[str], None] | None = None, **sizes: int) -> tuple[CorpusEvaluator, dict]:
    """Train on ``items`` (train split); returns the evaluator and a small training log.

    ``sizes`` override ``CorpusEvaluatorConfig`` widths (``hidden``, ``emb_dim``, ``word_dim``).
    ``threads``: torch threads while training (1 is fastest on a shared 2-core machine).
    """
    with torch_threads(threads):
        return _train(items, mean, std, steps, batch, lr, seed, max_seconds, log, sizes)


def _train(items, mean, std, steps, batch, lr, seed, max_seconds, log, sizes):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    vocab = build_vocab(items)
    cfg = CorpusEvaluatorConfig(feature_dim=int(np.asarray(mean).shape[0]), vocab_size=len(vocab), **sizes)
    net = CorpusEvaluatorNet(cfg)
    ev = CorpusEvaluator(net, vocab, mean, std)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    warm = max(1, steps // 20)  # linear warm-up, then cosine decay to 5 % of lr
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warm) * (
        0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))))
    t0, history = time.time(), []
    net.train()
    for step in range(steps):
        captions, crops = _draw_batch(items, rng.choice(len(items), batch, replace=len(items) < batch), rng)
        motions, lengths = pad_batch(crops, ev.mean, ev.std)
        t = net.text(*ev.encode_words(captions))
        m = net.motion(torch.from_numpy(motions), torch.from_numpy(lengths))
        logits = t @ m.T / net.log_temp.exp().clamp(min=1e-3)
        same = np.array([[a.text == b.text for b in captions] for a in captions]) & ~np.eye(batch, dtype=bool)
        logits = logits.masked_fill(torch.from_numpy(same), float("-inf"))
        target = torch.arange(batch)
        loss = 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
        if log and (step % 100 == 0 or step == steps - 1):
            log(f"corpus evaluator step {step + 1}/{steps} loss {np.mean(history[-100:]):.3f} "
                f"({time.time() - t0:.0f} s)")
        if max_seconds is not None and time.time() - t0 > max_seconds:
            break
    net.eval()
    info = {"steps": len(history), "batch": batch, "lr": lr, "seed": seed, "seconds": round(time.time() - t0, 1),
            "final_loss": float(np.mean(history[-50:])), "train_items": len(items), "vocab": len(vocab)}
    return ev, info
