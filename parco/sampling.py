"""The one sampler: batched, KV-cached autoregressive decoding of all parts (reference §5).

``sample(model, cond)`` feeds the condition token, then one token per part per step,
reusing cached keys and values, so each step costs one position instead of the whole
prefix (the official sampler recomputes the full prefix every step).

Stop rule (official): a sample stops at the first step where **any** part predicts End
(id K); every part is cut there, so ``lengths[b]`` is that step index. Without End a
sample runs ``max_tokens`` (<= 50) steps, i.e. 50 tokens = 200 frames. The official
code runs a 51st pass and discards its token; it is skipped here (same tokens). A
sample whose first prediction is End has length 0.

Result: ``tokens (B, P, L_max)`` in ``model.part_names`` order, ``L_max = max(lengths)``;
positions at or beyond a sample's length hold Pad (K+1). End is never included.
Decoding a length-0 sample: ``ParCoVQVAE.decode`` returns ``(B, 0, C)`` tensors; the
official evaluation instead decodes one code of id 1 (4 frames). ``decode_ids(b)``
gives per-sample ids with that official substitution (``empty_code=None`` keeps 0).

Finished samples leave the batch (their rows are dropped from the KV cache), so a
batch costs what its running samples need.

Modes: greedy (argmax, lowest id wins ties) or categorical with ``temperature`` and
optional ``top_k``; ``generator`` makes categorical draws reproducible. The sampler
runs under ``no_grad`` and honours the model's train/eval state (the official demo
samples in train() mode with dropout on; with a KV cache the dropout masks of cached
positions are drawn once rather than once per pass).

**Decoding plan.** The sampler does not call the modules: a :class:`DecodePlan` reads
the weights of ``model.parts`` once and runs each step as plain functional ops (one
position, per-part ``F.linear``; a step is bound by reading the weights, so the plan
keeps per-op work minimal). Plans are cached per model and precision and rebuilt when
any parameter changes (tensor identity, storage or in-place version), so training
loops can call ``sample`` between optimiser steps. ``precision``:

* ``"fp32"``: the model's own weights (no copy); token-exact with the full recompute.
* ``"bf16"``: block and FuseMLP matmul weights stored in bfloat16 (half the bytes);
  activations, biases, LayerNorms, the KV cache, the condition projection and the
  heads stay float32.
* ``"int8"``: the same matmuls with weights quantised per output channel to int8 (a
  quarter of the bytes), activations quantised per call (fbgemm dynamic quantisation,
  7-bit range). With B > 1 the activation scale is shared by the rows of a batch, so a
  sample's tokens can depend on its batch mates.

The reduced-precision modes are approximations: they keep the greedy tokens of the
trained embedded model (tested) but may differ on random weights.
"""
from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from parco.transformer import ParCoTransformer

OFFICIAL_EMPTY_CODE = 1  # code id the official evaluation decodes for a length-0 sample
PRECISIONS = ("fp32", "bf16", "int8")


@dataclass
class SampleResult:
    tokens: torch.Tensor          # (B, P, L_max) int64, Pad beyond each length
    lengths: torch.Tensor         # (B,) int64 tokens per part (frames = 4 * length)
    part_names: tuple[str, ...]
    logits: torch.Tensor | None = None  # (B, P, steps, K+1) float32, only with return_logits=True;
    #                                     zeros at steps after a sample stopped

    def decode_ids(self, b: int, empty_code: int | None = OFFICIAL_EMPTY_CODE) -> dict[str, torch.Tensor]:
        """Ids of sample ``b`` for ``ParCoVQVAE.decode``: ``{part: LongTensor (1, L_b)}``."""
        n = int(self.lengths[b])
        ids = self.tokens[b, :, :n]
        if n == 0 and empty_code is not None:
            ids = torch.full((len(self.part_names), 1), empty_code, dtype=torch.long, device=self.tokens.device)
        return {name: ids[i][None] for i, name in enumerate(self.part_names)}


# ----- linear layers per precision --------------------------------------------------------
def _fp32_linear(layer: torch.nn.Linear):
    w, b = layer.weight.detach(), None if layer.bias is None else layer.bias.detach()
    return lambda x: F.linear(x, w, b)


def _bf16_linear(layer: torch.nn.Linear):
    w = layer.weight.detach().to(torch.bfloat16)
    if layer.bias is None:
        return lambda x: F.linear(x.to(torch.bfloat16), w).float()
    b = layer.bias.detach().float()
    return lambda x: F.linear(x.to(torch.bfloat16), w).float().add_(b)


def _int8_linear(layer: torch.nn.Linear):
    w = layer.weight.detach().float()
    scale = (w.abs().amax(dim=1) / 127.0).clamp_min(1e-12).double()
    with warnings.catch_warnings():  # torch 2.13 flags quantised tensors as deprecated; fbgemm still needs them
        warnings.simplefilter("ignore", UserWarning)
        qw = torch.quantize_per_channel(w, scale, torch.zeros_like(scale, dtype=torch.long), 0, torch.qint8)
    packed = torch.ops.quantized.linear_prepack(qw, None if layer.bias is None else layer.bias.detach().float())
    op = torch.ops.quantized.linear_dynamic
    return lambda x: op(x, packed, True)


_LINEARS = {"fp32": _fp32_linear, "bf16": _bf16_linear, "int8": _int8_linear}


def _ln(norm: torch.nn.LayerNorm):
    return norm.weight.detach(), norm.bias.detach(), norm.eps


class DecodePlan:
    """The weights of one model arranged for one-position KV-cached steps in one precision."""

    def __init__(self, model: ParCoTransformer, precision: str = "fp32"):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if precision == "int8" and model.pos_table.device.type != "cpu":
            raise ValueError("precision 'int8' runs on the CPU only; use 'fp32' or 'bf16' on this device")
        cfg = self.cfg = model.cfg
        self.precision = precision
        lin = _LINEARS[precision]
        parts = model.streams()
        self.pos = model.pos_table
        self.tok = torch.stack([p.tok_emb.weight.detach() for p in parts]).reshape(cfg.n_parts * cfg.vocab_size, -1)
        # the condition projection (once per sample) and the heads (0.5% of the bytes; they set
        # the logits directly) stay float32 in every precision
        self.cond = [_fp32_linear(p.cond_emb) for p in parts]
        self.blocks = [[(_ln(p.blocks[i].ln1), lin(p.blocks[i].attn.qkv), lin(p.blocks[i].attn.proj),
                         _ln(p.blocks[i].ln2), lin(p.blocks[i].mlp["fc"]), lin(p.blocks[i].mlp["proj"]))
                        for p in parts] for i in range(cfg.n_layers)]
        self.coord = [None] + [[(_ln(p.coord[str(i)].ln), [lin(f) for f in p.coord[str(i)].fuse]) for p in parts]
                               for i in range(1, cfg.n_layers)] if cfg.fuse else None
        self.ln_f = [_ln(p.ln_f) for p in parts]
        self.head = [_fp32_linear(p.head) for p in parts]
        self.offsets = torch.arange(cfg.n_parts, device=self.pos.device) * cfg.vocab_size

    def new_cache(self, batch: int) -> list[list[torch.Tensor]]:
        """Keys and values per layer and part: ``(2, B, H, block_size, head_dim)`` float32."""
        cfg = self.cfg
        shape = (2, batch, cfg.n_heads, cfg.block_size, cfg.head_dim)
        return [[torch.zeros(shape, device=self.pos.device) for _ in range(cfg.n_parts)] for _ in range(cfg.n_layers)]

    @staticmethod
    def keep(cache: list[list[torch.Tensor]], rows: torch.Tensor) -> None:
        """Keep only the batch rows where ``rows`` (B,) bool is set."""
        for layer in cache:
            for p, kv in enumerate(layer):
                layer[p] = kv[:, rows]

    def step(self, tok: torch.Tensor | None, cond: torch.Tensor | None, cache, pos: int,
             dropout: float = 0.0) -> torch.Tensor:
        """Position ``pos``: the condition token (``pos == 0``, ``cond (B, cond_dim)``) or the ids
        ``tok (B, P)``. Writes keys/values at ``pos``; returns logits ``(B, P, K+1)`` float32."""
        cfg = self.cfg
        P, d, H = cfg.n_parts, cfg.d_model, cfg.n_heads
        if pos == 0:
            cond = cond.float()
            xs = [f(cond) + self.pos[0] for f in self.cond]
        else:
            x = F.embedding(tok + self.offsets, self.tok) + self.pos[pos]   # (B, P, d)
            xs = list(x.unbind(1))
        B = xs[0].shape[0]
        alpha = cfg.alpha
        sdpa = F.scaled_dot_product_attention
        for i, layer in enumerate(self.blocks):
            if i and self.coord is not None:
                coord = self.coord[i]
                if cfg.fuse_variant == "paper":
                    src = xs
                else:
                    src = [F.layer_norm(x, (d,), *c[0]) for x, c in zip(xs, coord)]
                new = []
                for p, (norm, fuse) in enumerate(coord):
                    y = torch.cat(src[:p] + src[p + 1:], 1)
                    for f in fuse:
                        y = F.gelu(f(y))
                    new.append(F.layer_norm(torch.add(xs[p], y, alpha=alpha), (d,), *norm)
                               if cfg.fuse_variant == "paper" else torch.add(src[p], y, alpha=alpha))
                xs = new
            kvs = cache[i]
            for p, (ln1, qkv, proj, ln2, fc, fc2) in enumerate(layer):
                x = xs[p]
                h = qkv(F.layer_norm(x, (d,), *ln1))                       # (B, 3d)
                kv = kvs[p]
                kv[:, :, :, pos] = h[:, d:].view(B, 2, H, d // H).transpose(0, 1)
                y = sdpa(h[:, :d].view(B, H, 1, d // H), kv[0, :, :, :pos + 1], kv[1, :, :, :pos + 1],
                         dropout_p=dropout)
                y = proj(y.view(B, d))
                x = x + (F.dropout(y, dropout) if dropout else y)
                y = fc2(F.gelu(fc(F.layer_norm(x, (d,), *ln2))))
                xs[p] = x + (F.dropout(y, dropout) if dropout else y)
        return torch.stack([head(F.layer_norm(x, (d,), *ln)) for x, head, ln in zip(xs, self.head, self.ln_f)], 1)


_PLANS: "weakref.WeakKeyDictionary[ParCoTransformer, dict]" = weakref.WeakKeyDictionary()


def _signature(model: ParCoTransformer) -> tuple:
    return tuple((id(p), p.data_ptr(), p._version, p.dtype, p.device) for p in model.parameters())


def decode_plan(model: ParCoTransformer, precision: str = "fp32") -> DecodePlan:
    """The cached plan of ``model`` in ``precision`` (rebuilt when a parameter changed)."""
    plans = _PLANS.setdefault(model, {})
    sig = _signature(model)
    entry = plans.get(precision)
    if entry is None or entry[0] != sig:
        with torch.no_grad():
            plans[precision] = entry = (sig, DecodePlan(model, precision))
    return entry[1]


def _choose(logits: torch.Tensor, greedy: bool, top_k: int | None, temperature: float,
            generator: torch.Generator | None) -> torch.Tensor:
    """``(B, P, K+1)`` logits -> ``(B, P)`` ids."""
    if greedy:
        return logits.argmax(dim=-1)
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0 for categorical sampling, got {temperature}")
    z = logits / temperature
    if top_k is not None:
        if top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        kth = torch.topk(z, min(top_k, z.shape[-1]), dim=-1).values[..., -1:]
        z = z.masked_fill(z < kth, float("-inf"))
    probs = torch.softmax(z, dim=-1).reshape(-1, z.shape[-1])
    return torch.multinomial(probs, 1, generator=generator).view(z.shape[:-1])


@torch.no_grad()
def sample(model: ParCoTransformer, cond: torch.Tensor, *, greedy: bool = True, top_k: int | None = None,
           temperature: float = 1.0, generator: torch.Generator | None = None, max_tokens: int = 50,
           min_tokens: int = 0, return_logits: bool = False, precision: str = "fp32") -> SampleResult:
    """Sample token sequences for a batch of conditions ``cond (B, cond_dim)``.

    ``min_tokens``: End is masked out (logit -inf) at steps ``< min_tokens``; with
    ``min_tokens == max_tokens`` every sample has exactly that length (a requested
    duration; the benchmark's "always 50 tokens"). Returned logits are unmasked.
    ``precision``: ``"fp32"`` (exact), ``"bf16"`` or ``"int8"`` weights (see the module doc).
    """
    cfg = model.cfg
    if cond.ndim != 2 or cond.shape[1] != cfg.cond_dim:
        raise ValueError(f"cond must be (B, {cfg.cond_dim}), got {tuple(cond.shape)}")
    if not 0 <= max_tokens <= cfg.max_tokens:
        raise ValueError(f"max_tokens must be in 0..{cfg.max_tokens}, got {max_tokens}")
    if not 0 <= min_tokens <= max_tokens:
        raise ValueError(f"min_tokens must be in 0..max_tokens ({max_tokens}), got {min_tokens}")
    plan = decode_plan(model, precision)
    drop = cfg.dropout if model.training else 0.0
    B, P, dev = cond.shape[0], cfg.n_parts, cond.device
    cache = plan.new_cache(B)
    logits = plan.step(None, cond, cache, 0, drop)                         # (B_active, P, K+1)
    lengths = torch.full((B,), max_tokens, dtype=torch.long, device=dev)
    out = torch.full((B, P, max_tokens), cfg.pad_id, dtype=torch.long, device=dev)
    kept = torch.zeros(B, P, max_tokens, cfg.n_outputs, device=dev) if return_logits else None
    active = torch.arange(B, device=dev)                                  # original index of each row
    steps = 0
    for k in range(max_tokens):
        steps = k + 1
        if kept is not None:
            kept[active, :, k] = logits
        if k < min_tokens:
            logits[..., cfg.end_id] = float("-inf")
        tok = _choose(logits, greedy, top_k, temperature, generator)         # (B_active, P)
        ended = (tok == cfg.end_id).any(dim=1)
        lengths[active[ended]] = k
        live = ~ended
        out[active[live], :, k] = tok[live]
        if not bool(live.any()) or k + 1 == max_tokens:
            break
        if bool(ended.any()):  # drop finished samples from the batch and the cache
            active, tok = active[live], tok[live]
            plan.keep(cache, live)
        logits = plan.step(tok, None, cache, k + 1, drop)
    l_max = int(lengths.max()) if B else 0
    out = out[:, :, :l_max]
    all_logits = kept[:, :, :steps] if kept is not None else None
    return SampleResult(out, lengths, model.part_names, all_logits)


__all__ = ["sample", "SampleResult", "DecodePlan", "decode_plan", "PRECISIONS", "OFFICIAL_EMPTY_CODE"]
