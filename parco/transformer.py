"""Part-coordinated transformer (reference §4.3; official ``TransformerFuseHiddenDim``).

Contract: ``forward(idx: LongTensor (B, P, t), cond: (B, cond_dim)) -> logits
(B, P, t+1, K+1)``; position k of the output predicts motion token k of every part.
P = 6 parts in canonical order (``cfg.part_names``: the ``BodyPart`` values of
``parco.skeleton``), or 2 for Up&Low; 0 <= t <= 50.

Per part p: token embedding of the ids, a condition token ``Linear(cond)`` prepended,
a fixed sin/cos position table added. Layer 0 is a plain block. Before every later
layer i the coordination step runs (code variant): ``n_q = LN_{q,i}(x_q)`` for every
part, then ``x_p <- Block_{p,i}(n_p + alpha * FuseMLP_{p,i}(concat_{q != p} n_q))``; the
residual stream is *replaced* by the normalised one, updates are synchronous, the
fusion is per position (never mixes time), the concat order is canonical order with p
removed, and the FuseMLP is Linear((P-1)d -> h) GELU Linear(h -> d) GELU Linear(d -> d)
GELU with h = ((P-1)d + d)//2 and no dropout (the official final branch is dead code).
``cfg.fuse_variant="paper"`` runs the paper's Eq. 4 instead, ``LN(x_p + alpha *
MLP(x_q))`` on un-normalised streams; ``cfg.fuse=False`` drops coordination entirely.
Blocks are GPT pre-LN; the head is LN_f then a bias-free Linear(d -> K+1).

**Layout: one module per part.** ``model.parts`` is an ``nn.ModuleDict`` keyed by part
name; each :class:`PartStream` owns its token embedding, condition projection, blocks,
pre-fuse LayerNorms and FuseMLPs (``coord[str(i)]``, run before block i) and head, like
the official model (nothing is shared across parts or layers). State-dict keys are
``parts.{part}.{tok_emb,cond_emb,blocks.i.{ln1,attn.qkv,attn.proj,ln2,mlp.fc,mlp.proj},
coord.i.{ln,fuse.0..2},ln_f,head}.*``; the q/k/v projections are one Linear stacked in
q, k, v order (``attn.qkv``). Checkpoints of the earlier stacked layout (every weight
with a leading part axis) are migrated by ``parco.checkpoint``.

This module is the training / full-recompute path (plain per-part module calls).
KV-cached decoding, reduced-precision weights and the fused multi-part fast paths live
in ``parco.sampling``, which reads the weights of these modules.
"""
from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from parco.config import TransformerConfig


def sincos_table(length: int, dim: int) -> torch.Tensor:
    """Fixed position table (length, dim): sin on even, cos on odd channels, base 10000."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)
    return table


def _linear(d_in: int, d_out: int, bias: bool = True) -> nn.Linear:
    """Official init: weight N(0, 0.02), bias 0."""
    layer = nn.Linear(d_in, d_out, bias=bias)
    nn.init.normal_(layer.weight, 0.0, 0.02)
    if bias:
        nn.init.zeros_(layer.bias)
    return layer


class Attention(nn.Module):
    """Causal multi-head self-attention of one part: ``qkv`` (q, k, v stacked), ``proj``."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        d = cfg.d_model
        self.qkv = _linear(d, 3 * d)
        self.proj = _linear(d, d)
        self.n_heads, self.dropout = cfg.n_heads, cfg.dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, d = x.shape
        H = self.n_heads
        q, k, v = self.qkv(x).view(B, T, 3, H, d // H).permute(2, 0, 3, 1, 4)  # 3 x (B, H, T, hd)
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=True)
        y = self.proj(y.transpose(1, 2).reshape(B, T, d))
        return F.dropout(y, drop, True) if drop else y


class Block(nn.Module):
    """GPT pre-LN block of one part: ``x += Attn(LN1(x)); x += MLP(LN2(x))``."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        d = cfg.d_model
        self.ln1 = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.attn = Attention(cfg)
        self.ln2 = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.mlp = nn.ModuleDict({"fc": _linear(d, cfg.ff_mult * d), "proj": _linear(cfg.ff_mult * d, d)})
        self.dropout = cfg.dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        h = self.mlp["proj"](F.gelu(self.mlp["fc"](self.ln2(x))))
        return x + (F.dropout(h, self.dropout, True) if self.training and self.dropout else h)


class Coordination(nn.Module):
    """One part's pre-fuse LayerNorm and FuseMLP over the other parts' streams (one layer)."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        d = cfg.d_model
        d_in = (cfg.n_parts - 1) * d
        hidden = (d_in + d) // 2
        self.ln = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.fuse = nn.ModuleList([_linear(d_in, hidden), _linear(hidden, d), _linear(d, d)])

    def mlp(self, others: torch.Tensor) -> torch.Tensor:
        """``(..., (P-1) d)`` other parts' streams in canonical order -> ``(..., d)``."""
        for layer in self.fuse:
            others = F.gelu(layer(others))
        return others


class PartStream(nn.Module):
    """Everything one part owns: embeddings, blocks, coordination before blocks 1.., head."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        d = cfg.d_model
        self.tok_emb = nn.Embedding(cfg.vocab_size, d)
        nn.init.normal_(self.tok_emb.weight, 0.0, 0.02)
        self.cond_emb = _linear(cfg.cond_dim, d)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layers)])
        # coord[str(i)] runs before block i (i = 1..n_layers-1), named like the official ln_i / fuse_i.
        self.coord = nn.ModuleDict({str(i): Coordination(cfg) for i in range(1, cfg.n_layers)} if cfg.fuse else {})
        self.ln_f = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.head = _linear(d, cfg.n_outputs, bias=False)


class ParCoTransformer(nn.Module):
    """P causal transformers (``parts[name]``) that read each other's normalised streams
    before every layer but the first."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.cfg = cfg
        self.parts = nn.ModuleDict({name: PartStream(cfg) for name in cfg.part_names})
        self.register_buffer("pos_table", sincos_table(cfg.block_size, cfg.d_model), persistent=False)

    @property
    def part_names(self) -> tuple[str, ...]:
        return self.cfg.part_names

    def streams(self) -> list[PartStream]:
        """The part modules in canonical order."""
        return [self.parts[name] for name in self.cfg.part_names]

    # ----- pieces ---------------------------------------------------------------------
    def embed(self, idx: torch.Tensor, cond: torch.Tensor) -> list[torch.Tensor]:
        """``idx (B, P, t)``, ``cond (B, cond_dim)`` -> per part ``(B, t+1, d)`` (condition token first)."""
        t = idx.shape[-1]
        if t + 1 > self.cfg.block_size:
            raise ValueError(f"sequence of {t + 1} positions exceeds block_size {self.cfg.block_size}")
        cond = cond.to(self.pos_table.dtype)
        pos = self.pos_table[: t + 1]
        return [torch.cat([part.cond_emb(cond)[:, None], part.tok_emb(idx[:, p])], dim=1) + pos
                for p, part in enumerate(self.streams())]

    def coordinate(self, xs: list[torch.Tensor], layer: int) -> list[torch.Tensor]:
        """The coordination step before block ``layer`` (>= 1) for all parts, synchronously."""
        coords = [part.coord[str(layer)] for part in self.streams()]
        alpha, P = self.cfg.alpha, len(xs)
        if self.cfg.fuse_variant == "paper":
            return [c.ln(xs[p] + alpha * c.mlp(torch.cat([xs[q] for q in range(P) if q != p], -1)))
                    for p, c in enumerate(coords)]
        ns = [c.ln(x) for c, x in zip(coords, xs)]
        return [ns[p] + alpha * c.mlp(torch.cat([ns[q] for q in range(P) if q != p], -1))
                for p, c in enumerate(coords)]

    # ----- public API -----------------------------------------------------------------
    def forward(self, idx: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``idx (B, P, t)`` ids, ``cond (B, cond_dim)`` -> logits ``(B, P, t+1, K+1)`` float32."""
        if idx.ndim != 3 or idx.shape[1] != self.cfg.n_parts:
            raise ValueError(f"idx must be (B, {self.cfg.n_parts}, t), got {tuple(idx.shape)}")
        if cond.ndim != 2 or cond.shape != (idx.shape[0], self.cfg.cond_dim):
            raise ValueError(f"cond must be ({idx.shape[0]}, {self.cfg.cond_dim}), got {tuple(cond.shape)}")
        xs = self.embed(idx, cond)
        parts = self.streams()
        for i in range(self.cfg.n_layers):
            if i > 0 and self.cfg.fuse:
                xs = self.coordinate(xs, i)
            xs = [part.blocks[i](x) for part, x in zip(parts, xs)]
        return torch.stack([part.head(part.ln_f(x)) for part, x in zip(parts, xs)], dim=1).float()

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters and the fixed position-table values (counted per part, like the
        official ``pos_embed`` Parameter with ``requires_grad=False``)."""
        trainable = sum(p.numel() for p in self.parameters())
        fixed = self.cfg.n_parts * self.pos_table.numel()
        return {"trainable": trainable, "fixed": fixed, "total": trainable + fixed}


def deepened_state(model: ParCoTransformer, state: dict[str, torch.Tensor], layers: int) -> dict[str, torch.Tensor]:
    """``state`` of a model with ``layers`` layers (otherwise ``model``'s config) plus ``model``'s own layers
    ``layers..n_layers-1`` set to start as the identity, so that training a deeper model can start from a
    trained shallower one's outputs.

    Each new block's output projections (``attn.proj``, ``mlp.proj``) are zero, so the block adds nothing; each
    new coordination step's last FuseMLP layer is zero (GELU(0) = 0: the fusion adds nothing) and its
    LayerNorm has unit gain and zero shift. The step still replaces the stream by its normalised value,
    which ``ln_f`` then normalises again: the logits change only through the LayerNorm eps (by 5e-6 of
    their largest value on the embedded model).
    The new layers' other weights keep ``model``'s initialisation, so they learn once the projections do."""
    if not 0 < layers <= model.cfg.n_layers:
        raise ValueError(f"layers must be in 1..{model.cfg.n_layers}, got {layers}")
    out = dict(state)
    for name, part in model.parts.items():
        for i in range(layers, model.cfg.n_layers):
            block = copy.deepcopy(part.blocks[i])
            zeroed = [block.attn.proj, block.mlp["proj"]]
            new = {f"blocks.{i}": block}
            if model.cfg.fuse:
                coord = copy.deepcopy(part.coord[str(i)])
                nn.init.ones_(coord.ln.weight)
                nn.init.zeros_(coord.ln.bias)
                zeroed.append(coord.fuse[-1])
                new[f"coord.{i}"] = coord
            for layer in zeroed:
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
            out |= {f"parts.{name}.{prefix}.{k}": v for prefix, module in new.items()
                    for k, v in module.state_dict().items()}
    return out


__all__ = ["ParCoTransformer", "PartStream", "Block", "Attention", "Coordination", "sincos_table", "deepened_state"]
