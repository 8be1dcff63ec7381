"""EMA codebook with dead-code reset (official ``QuantizeEMAReset``; reference §3.3).

Calling convention (after vector-quantize-pytorch): ``forward(z)`` with channels-first
latents ``z: (B, D, L)`` returns a :class:`QuantizerOutput` with the straight-through
quantized latents, the code indices ``(B, L)``, the commitment loss and the batch
perplexity; :meth:`EMAResetQuantizer.indices_to_codes` is the inverse of the lookup.

Behaviour, as in the official code:

* ``codebook`` (K, D) is a persistent buffer, zero-initialised; it is the only state
  saved in a checkpoint. The EMA accumulators ``code_sum``/``code_count`` and the
  ``initialized`` flag are non-persistent buffers, so a resumed training run
  re-initialises the codebook from its first batch (official behaviour, §3.3), unless
  :meth:`EMAResetQuantizer.warm_start` continues from the loaded codebook (``train vq --init``).
* The first *training* forward initialises the codebook from the batch latents (tiled
  with N(0, (0.01/sqrt(D))^2) noise when the batch has fewer than K latents).
* Lookup by squared L2 ``|x|^2 - 2 x.c + |c|^2``, argmin (lowest index wins ties).
* Training forward, after the lookup: EMA of per-code sums and counts with decay mu;
  codes with EMA count >= 1 become ``code_sum / code_count``; the others ("dead") are
  replaced by the batch latent at the same row position (not a random draw).
* Output ``z + sg(z_q - z)``; ``commit = MSE(z, sg(z_q))``. There is no codebook loss
  term (paper Eq. 2 has one): the codebook is a buffer moved by the EMA, not by gradients.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


class QuantizerOutput(NamedTuple):
    quantized: torch.Tensor    # (B, D, L) straight-through latents
    indices: torch.Tensor      # (B, L) int64 code ids
    commit_loss: torch.Tensor  # () MSE(z, sg(z_q))
    perplexity: torch.Tensor   # () exp(entropy of the batch code histogram), for logging


class EMAResetQuantizer(nn.Module):
    """K codes of dimension D, updated by EMA with dead-code reset."""

    def __init__(self, codebook_size: int, code_dim: int, mu: float = 0.99):
        super().__init__()
        self.codebook_size = int(codebook_size)
        self.code_dim = int(code_dim)
        self.mu = float(mu)
        self.register_buffer("codebook", torch.zeros(self.codebook_size, self.code_dim))
        self.register_buffer("code_sum", torch.zeros(self.codebook_size, self.code_dim), persistent=False)
        self.register_buffer("code_count", torch.zeros(self.codebook_size), persistent=False)
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool), persistent=False)
        self.frozen = False   # True: the codebook stays as loaded even in training mode (decoder-only fine-tune)

    # ----- helpers ----------------------------------------------------------------------
    def _tile(self, x: torch.Tensor) -> torch.Tensor:
        """At least K rows: ``x`` itself, or ``x`` repeated ceil(K/N) times plus small noise."""
        n = x.shape[0]
        if n >= self.codebook_size:
            return x
        repeats = (self.codebook_size + n - 1) // n
        out = x.repeat(repeats, 1)
        return out + torch.randn_like(out) * (0.01 / self.code_dim ** 0.5)

    @torch.no_grad()
    def _init_codebook(self, x: torch.Tensor) -> None:
        rows = self._tile(x)[: self.codebook_size]
        self.codebook.copy_(rows)
        self.code_sum.copy_(rows)
        self.code_count.fill_(1.0)
        self.initialized.fill_(True)

    @torch.no_grad()
    def warm_start(self, count: float) -> None:
        """Continue training from the loaded ``codebook`` instead of re-initialising it from the first batch:
        every code starts alive with EMA count ``count`` (> 0; about the latents per code of one batch) and the
        matching sum, so the first EMA steps move the codes by ``1 - mu`` and dead-code reset acts as usual."""
        if not count > 0:
            raise ValueError(f"warm-start count must be > 0, got {count}")
        self.code_count.fill_(float(count))
        self.code_sum.copy_(self.codebook * float(count))
        self.initialized.fill_(True)

    def quantize(self, x: torch.Tensor) -> torch.Tensor:
        """Nearest code ids of flat latents ``x: (N, D)`` -> ``(N,)``."""
        c = self.codebook.to(x.dtype)
        dist = (x * x).sum(-1, keepdim=True) - 2.0 * x @ c.t() + (c * c).sum(-1)[None, :]  # (N, K)
        return dist.argmin(dim=-1)

    def indices_to_codes(self, indices: torch.Tensor) -> torch.Tensor:
        """Code ids ``(B, L)`` -> channels-first code vectors ``(B, D, L)``."""
        return F.embedding(indices, self.codebook).permute(0, 2, 1).contiguous()

    @torch.no_grad()
    def _ema_update(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        onehot = torch.zeros(self.codebook_size, x.shape[0], device=x.device, dtype=x.dtype)
        onehot.scatter_(0, idx[None, :], 1.0)                         # (K, N)
        batch_sum = onehot @ x                                         # (K, D)
        batch_count = onehot.sum(dim=-1)                               # (K,)
        reset_rows = self._tile(x)[: self.codebook_size]               # dead code k <- latent k
        self.code_sum.mul_(self.mu).add_(batch_sum, alpha=1.0 - self.mu)
        self.code_count.mul_(self.mu).add_(batch_count, alpha=1.0 - self.mu)
        alive = (self.code_count >= 1.0)[:, None].to(x.dtype)
        centres = self.code_sum / self.code_count[:, None]
        self.codebook.copy_(alive * centres + (1.0 - alive) * reset_rows)
        return _perplexity(batch_count)

    # ----- forward ----------------------------------------------------------------------
    def forward(self, z: torch.Tensor) -> QuantizerOutput:
        """Quantize channels-first latents ``z: (B, D, L)``."""
        b, d, length = z.shape
        if d != self.code_dim:
            raise ValueError(f"quantizer expects {self.code_dim} channels, got z of shape {tuple(z.shape)}")
        x = z.permute(0, 2, 1).reshape(-1, d).float()                   # (B*L, D)
        update = self.training and not self.frozen
        # float32 under a bf16 autocast too (training's --amp / --cpu-amp): bf16 distances would pick other codes
        # and bf16 sums would round the EMA statistics
        with torch.autocast(x.device.type, enabled=False):
            if update and not bool(self.initialized):
                self._init_codebook(x.detach())
            idx = self.quantize(x)
            x_q = F.embedding(idx, self.codebook)                      # looked up before the EMA update
            if update:
                perplexity = self._ema_update(x.detach(), idx)
            else:
                perplexity = _perplexity(torch.bincount(idx, minlength=self.codebook_size).to(x.dtype))
            commit = F.mse_loss(x, x_q.detach())
        x_st = x + (x_q - x).detach()
        quantized = x_st.view(b, length, d).permute(0, 2, 1).contiguous().to(z.dtype)
        return QuantizerOutput(quantized, idx.view(b, length), commit, perplexity)


def _perplexity(counts: torch.Tensor) -> torch.Tensor:
    prob = counts / counts.sum().clamp_min(1.0)
    return torch.exp(-(prob * torch.log(prob + 1e-7)).sum())


__all__ = ["EMAResetQuantizer", "QuantizerOutput"]
