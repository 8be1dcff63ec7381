"""Training-side helpers over ``parco.checkpoint`` (the one checkpoint format).

``save_bundle`` writes a generation/training checkpoint directory (VQ-VAE, optional
transformer, statistics, text-encoder spec, JSON metadata); ``load_bundle`` reads one
(optionally skipping the transformer); ``load_weights_into`` copies a checkpoint's
weights into a live model when a run resumes.
"""
from __future__ import annotations

from pathlib import Path

import torch

from parco.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from parco.errors import ContractError
from parco.transformer import ParCoTransformer


def save_bundle(path: str | Path, *, vq, mean, std, transformer=None, text_encoder: dict | None = None,
                meta: dict | None = None) -> Path:
    return save_checkpoint(path, Checkpoint(dataset=vq.dataset, vqvae=vq, transformer=transformer, mean=mean,
                                            std=std, text_encoder=text_encoder, extra=dict(meta or {})))


def load_bundle(path: str | Path, *, with_transformer: bool = True, need_transformer: bool = False) -> Checkpoint:
    ckpt = load_checkpoint(path)
    if ckpt.vqvae is None or ckpt.mean is None:
        raise ContractError(path, "checkpoint has no VQ-VAE or no statistics; expected a `parco train vq` "
                                  "or `parco train t2m` output directory (RUN/best or RUN/last)")
    if need_transformer and ckpt.transformer is None:
        raise ContractError(path, "checkpoint has no transformer; pass a `parco train t2m` checkpoint "
                                  "(RUN/best) or a converted official one")
    if not with_transformer:
        ckpt.transformer = None
    return ckpt


def load_weights_into(path: str | Path, model: torch.nn.Module) -> None:
    """Load the VQ-VAE or transformer weights stored in checkpoint ``path`` into ``model``."""
    ckpt = load_checkpoint(path)
    source = ckpt.transformer if isinstance(model, ParCoTransformer) else ckpt.vqvae
    if source is None:
        raise ContractError(path, f"no {type(model).__name__} weights to resume from")
    model.load_state_dict(source.state_dict())
