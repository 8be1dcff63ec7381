"""What gets evaluated: real motion, VQ-VAE reconstructions, or a text-to-motion checkpoint.

Each source is a ``protocol.MotionSource``: called with a batch of captions, the
ground-truth crops and the test items, it returns raw (un-normalised) (T_i, D)
features. ``CheckpointGenerator`` also serves the part-control experiments
(``generate(texts, rng)``).

* ``RealSource`` — an independent draw (caption, crop) of the same clip, i.e. a
  second pass of the loader: the paper's "Real motion" row.
* ``VQReconSource`` — each ground-truth crop (its own m_len, a multiple of 4)
  normalised with the checkpoint's statistics, split into parts, encoded, decoded,
  merged and de-normalised (reference §6.3, VQ-VAE evaluation).
* ``ModelSource`` — the checkpoint's text encoder and transformer, categorical
  ``sample`` (the official reported-metric mode), then VQ decode, merge, de-normalise.
  Empty samples decode the official single code 1 (4 frames).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from parco.errors import ParcoError


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory; ``default`` is the embedded model shipped in ``parco/assets/default``."""
    if str(path) == "default":
        path = Path(__file__).resolve().parents[1] / "assets" / "default"
    return Path(path)


class RealSource:
    name = "Real motion"

    def __call__(self, captions, crops, items, rng):
        return [it.draw(rng)[1] for it in items]


class _BundleMixin:
    def __init__(self, bundle):
        if bundle.vqvae is None or bundle.mean is None:
            raise ParcoError("checkpoint has no VQ-VAE or no feature statistics; it cannot be evaluated")
        self.bundle = bundle
        self.vq = bundle.vqvae.eval()
        self.dataset, self.partition = bundle.dataset, self.vq.cfg.parts
        self.mean, self.std = np.asarray(bundle.mean, np.float32), np.asarray(bundle.std, np.float32)

    def _decode(self, ids: dict[str, torch.Tensor]) -> np.ndarray:
        from parco.train.source import merge_parts

        parts = self.vq.decode(ids)                                        # part -> (1, 4L, C)
        whole = merge_parts(parts, self.dataset, self.partition)[0].numpy()
        return whole * self.std + self.mean


class VQReconSource(_BundleMixin):
    name = "VQ-VAE reconstruction"

    @torch.no_grad()
    def reconstruct(self, motion: np.ndarray) -> np.ndarray:
        from parco.train.source import split_parts

        n = (len(motion) // 4) * 4
        x = torch.from_numpy(((np.asarray(motion[:n], np.float32) - self.mean) / self.std)[None])
        parts = split_parts(x, self.dataset, self.partition)
        return self._decode(self.vq.encode({k: v.contiguous() for k, v in parts.items()}))

    def __call__(self, captions, crops, items, rng):
        return [self.reconstruct(c) for c in crops]


class CheckpointGenerator(_BundleMixin):
    """Text → raw features with a checkpoint's text encoder, transformer and VQ decoder."""

    def __init__(self, bundle, *, sampling=None, batch: int = 32, encoder=None, official: bool = True):
        super().__init__(bundle)
        if bundle.transformer is None:
            raise ParcoError("checkpoint has no transformer; it can only be evaluated as VQ reconstructions "
                             "(--source vq)")
        from parco.text import build_text_encoder

        self.trans = bundle.transformer.eval()
        # encoder: any object with encode(texts) -> (B, cond_dim); default: the checkpoint's own
        self.encoder = encoder or build_text_encoder(bundle.text_encoder or {"kind": "minilm"})
        self.batch = batch
        from parco.model_zoo import Sampling

        # sampling: a model_zoo.Sampling; its None fields take the official sampler's values (every id, stop rule
        # "any", guidance 1) or, with official=False, the checkpoint's recommendation (what parco run samples with).
        # Guidance other than 1 is refused for a model trained without null conditions.
        self.sampling = (sampling or Sampling()).resolve(bundle.extra, "the evaluated checkpoint", official=official)
        from parco.mirror import pairs_of

        self.pairs = pairs_of(bundle.extra_tensors, self.trans.part_names)   # mirror tables (parco.mirror)

    @torch.no_grad()
    def generate(self, texts: Sequence[str], rng: np.random.Generator, tokens: int | None = None) -> list[np.ndarray]:
        """Raw features of one sample per text; ``tokens``: every sample has exactly that many tokens
        (4 frames each; End masked before it) instead of the length the model chooses."""
        out: list[np.ndarray] = []
        for s in range(0, len(texts), self.batch):
            chunk = list(texts[s:s + self.batch])
            res = self.sample(chunk, rng, tokens=tokens)
            out += [self._decode(res.decode_ids(b)) for b in range(len(chunk))]
        return out

    @torch.no_grad()
    def sample(self, texts: Sequence[str], rng: np.random.Generator, repeat: int = 1, tokens: int | None = None):
        """One ``parco.sampling.sample`` call with this generator's settings: ``repeat`` samples of each text
        (rows in text order), categorical draws seeded from ``rng``; ``tokens``: a fixed length in tokens."""
        from parco.sampling import sample

        conds = self.sampling.conditions(self.encoder, texts, repeat, self.pairs)
        gen = torch.Generator().manual_seed(int(rng.integers(2 ** 31)))
        fixed = {} if tokens is None else {"min_tokens": int(tokens), "max_tokens": int(tokens)}
        return sample(self.trans, **conds, generator=gen, **self.sampling.options(), **fixed)


class RerankedGenerator:
    """The product pipeline's pick: ``n`` candidates per text from one batched sampling call (the base
    generator's settings), each decoded to joints, and the one ``parco.pipeline.select_candidate`` keeps
    with the text match of the shipped corpus evaluator (balance gate: the foot cleanup's support
    distance).  Returns the kept candidate's raw features (the cleanup leaves features as they are).
    Its outputs are chosen by the corpus evaluator, so R-precision, FID etc. with that evaluator are
    biased for them; the part classifier (the judge of part control) never takes part in the choice."""

    def __init__(self, base: CheckpointGenerator, n: int, robot="default"):
        if n < 1:
            raise ParcoError(f"candidates per prompt must be >= 1, got {n}")
        self.base, self.n, self.robot = base, int(n), robot
        self.picks: list[int] = []

    @torch.no_grad()
    def generate(self, texts: Sequence[str], rng: np.random.Generator) -> list[np.ndarray]:
        from parco.features import decode
        from parco.motion import HumanMotion
        from parco.pipeline import candidate_match, select_candidate
        from parco.skeleton import skeleton_for

        b, sk = self.base, skeleton_for(self.base.dataset)
        per = max(1, b.batch // self.n)
        out: list[np.ndarray] = []
        for s in range(0, len(texts), per):
            chunk = list(texts[s:s + per])
            res = b.sample(chunk, rng, repeat=self.n)
            for t, text in enumerate(chunk):
                feats = [b._decode(res.decode_ids(t * self.n + k)) for k in range(self.n)]
                motions = [HumanMotion(joints=decode(f, b.dataset), fps=sk.fps, skeleton=sk.name, text=text,
                                       features=f) for f in feats]
                i = select_candidate(motions, self.robot, match=candidate_match(text, motions))[0]
                self.picks.append(i)
                out.append(feats[i])
        return out


class ModelSource:
    def __init__(self, generator: CheckpointGenerator, name: str = "ParCo (embedded)"):
        self.generator, self.name = generator, name

    def __call__(self, captions, crops, items, rng):
        return self.generator.generate([c.text for c in captions], rng)


def load_bundle(path: str | Path):
    """A ``parco.checkpoint.Checkpoint`` (VQ-VAE, optional transformer, statistics, text-encoder spec)."""
    from parco.checkpoint import load_checkpoint

    return load_checkpoint(resolve_checkpoint(path))
