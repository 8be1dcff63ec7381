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
optional ``top_k``; ``generator`` makes categorical draws reproducible. ``guidance=s`` (not in
the paper; 1 = off) adds classifier-free guidance: each sample also runs on the null condition
(zeros) in the same batch and every mode decides from ``u + s (c - u)``. The sampler
runs under ``no_grad`` and honours the model's train/eval state (the official demo
samples in train() mode with dropout on; with a KV cache the dropout masks of cached
positions are drawn once rather than once per pass).

**Paired draws** (``coupling``, not in the paper; categorical only): every part normally draws its code
on its own at each step, so two arms that should move as mirror images ("waves both hands") pick their
phase independently and drift apart. A :class:`Coupling` names sample rows and part pairs ``(a, b)`` with a
``(K, K)`` kernel ``W`` (``W[i, j]`` large when code ``j`` of part ``b`` is the mirror image of code ``i`` of
part ``a``; ``parco.mirror``). In those rows the pair's codes are drawn jointly among each part's ``top_k``
candidates (``MIRROR_CANDIDATES`` when sampling from every id) with probability
``p_a(i) p_b(j) (1 + scale W[i, j])``: independent where the kernel says nothing, mirror pairs favoured
where both parts find them plausible.

**Draw guidance** (``draw_guidance=w``, not in the paper; categorical sampling with ``top_k``): guidance picks
*which* codes are candidates and, by default, also how likely each is; a large scale sharpens the draw among
them and takes away the motion's variety (the embedded model on one draw of its corpus: FID 0.0053 at
guidance 1.5, 0.0084 at 2.75, but part control falls at 1.5; docs/results.md "Session 18"). With
``draw_guidance`` the ``top_k`` candidates are still those of the guided logits ``u + s (c - u) + m (c - n)``,
but the draw among them (and the stop rule's End probability) weighs them by ``u + w (c - u) + m (c - n)``:
text-following candidates at less sharpened odds. ``draw_tokens=n`` does this for the first ``n`` tokens only: on
the embedded corpus most of the FID that guidance costs is lost on a motion's first two tokens (a sharp first draw
starts the body off its rest pose), and later tokens at full guidance keep the part control (docs/results.md
"Session 18").

**Decoding plan.** The sampler does not call the modules: a :class:`DecodePlan` reads
the weights of ``model.parts`` once and runs each step as plain functional ops. In fp32
and bf16 the plan stacks the six parts' same-shaped weights of every layer once into
``(P, in, out)`` copies (the ModuleDict stays the owner; the plan is a cache), so a layer
runs one batched matmul per weight and one LayerNorm / GELU / attention call over the
``(P, rows, d)`` activations instead of one per part (paper preset, quiet: B = 1 fp32
2.68 -> 1.97 s per motion); torch int8 (no batched fbgemm kernel; native int8 is stacked) and
steps with dropout run per part. ``per_part_layout()`` builds and uses the per-part layout (benchmark side by side). Plans are cached per model and precision and rebuilt when
any parameter changes (tensor identity, storage or in-place version), so training
loops can call ``sample`` between optimiser steps. ``precision``:

* ``"fp32"``: float32 weights (per-part layout: the model's own tensors; stacked and native plans
  hold copies); token-exact with the full recompute.
* ``"bf16"``: block and FuseMLP matmul weights stored in bfloat16 (half the bytes);
  activations, biases, LayerNorms, the KV cache, the condition projection and the
  heads stay float32.
* ``"int8"``: the same matmuls with weights quantised per output channel to int8 (a
  quarter of the bytes). Native backend: activations quantised per row to int16, int32
  sums (AVX512-VNNI), so a row does not depend on its batch mates. Torch backend (per part):
  activations quantised per call (fbgemm dynamic quantisation, 7-bit range); with B > 1 the
  activation scale is shared by the rows of a batch, so a sample's tokens can depend on its
  batch mates.

The reduced-precision modes are approximations. The trained embedded model has greedy
decisions with top-2 logit margins near 1e-3, below their logit error, so they keep every
greedy decision that is not such a near-tie (tested) but not every greedy token.

**Draft decoding** (``draft="int8"`` or ``"bf16"``, greedy, eval mode): the draft plan
proposes up to ``draft_tokens`` tokens from its own KV cache, then one ``precision`` pass
over all of them (n positions at once, so the fp32 weights are read once per round instead
of once per token) verifies them; tokens are accepted up to the first one that differs
from the verified argmax, which replaces it. The result is the plain greedy result of
``precision`` (fp32: logits equal up to float32 rounding; a bf16 verify's many-row passes run
torch's bf16 ops, see Backends, so a bf16 verify matches plain bf16 only up to that rounding). With B > 1 a round advances by the
smallest acceptance among the rows, so it pays off at B = 1. The cheapest draft is the
native int8 plan (a quarter of fp32's weight bytes per step); the trained embedded model
accepts about as many of its proposals per round as random weights do (docs/results.md).
``draft_stats()`` counts rounds and accepted proposals.

**Backends.** A stacked fp32 / bf16 / int8 plan on the CPU runs on the ``"native"`` backend by default:
``parco.native`` compiles C kernels at first use (gcc ``-O3 -march=native``, cached on disk) and
a whole step is one C call per part slice (every layer: coordination input, FuseMLP, LayerNorms,
attention over the KV cache, the matmuls over weights packed into contiguous column blocks, with
bias, GELU and residual fused into them; the slices' threads meet at a barrier in C between layers); bf16 via AVX512-BF16 ``vdpbf16ps`` with float32 sums and
float32 outputs, where the torch bf16 path rounds matmul outputs to bfloat16; int8 via AVX512-VNNI
``vpdpwssd``; steps of
``NATIVE_BF16_MAX_ROWS`` or more rows run torch's bf16 ops, so bf16 tokens can depend on the
batch, as int8 tokens do). fp32 native is
token-exact with the full recompute (logits within float32 rounding). ``"torch"`` is the torch-op
path above; it is used where the kernels cannot run (no compiler, no AVX-512, bf16 without
AVX512-BF16 or int8 without AVX512-VNNI (one warning each), per-part layout, dropout steps, GPU) and chosen by ``backend="torch"`` or ``PARCO_SAMPLER_BACKEND=torch``
(``resolve_backend``; ``DecodePlan.backend`` says which ran).

**Threads.** On the CPU one small matrix-vector product runs on one core (MKL does not
split a 0.3-4 MB matrix), so the parts of every layer are split over
``torch.get_num_threads()`` Python threads (stacked layout: contiguous part slices, one
batched op per slice), each running its ops with one intra-op thread
(the ops and the native kernels' ctypes calls release the GIL); the same ops, so the same bits for
the native kernels; torch's batched ops over a slice of the parts may round the last float bits
differently from one op over all six (not on the AVX-512 machines; up to 5e-7 of float32 logits on an
AVX2-only AMD EPYC, which can flip only a near-tie).
``torch.get_num_threads()`` is restored
afterwards. Not with dropout on (the masks would be drawn in thread order), and not for
torch int8 steps of fewer than 8 rows (one thread is faster there). A native step's slices meet
at a spinning barrier between layers, so one multi-slice native step runs at a time (a lock), and
a slice that fails releases the others.
"""
from __future__ import annotations

import math
import numbers
import os
import threading
import warnings
import weakref
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from parco import native
from parco.transformer import ParCoTransformer

OFFICIAL_EMPTY_CODE = 1  # code id the official evaluation decodes for a length-0 sample
PRECISIONS = ("fp32", "bf16", "int8")
BACKENDS = ("native", "torch")
BACKEND_ENV = "PARCO_SAMPLER_BACKEND"   # "native" (default: where the kernels build) or "torch"
# From this many rows per step (batch x new positions) a native bf16 plan runs torch's bf16 ops: the
# step is compute-bound there, and oneDNN's AMX kernels beat vdpbf16ps, which does no more multiply-adds
# per cycle than fp32 FMAs on these CPUs (paper preset, B = 32, loaded machine: 0.43 vs 0.53 s/motion)
NATIVE_BF16_MAX_ROWS = 16


MIRROR_CANDIDATES = 16   # candidates per part of a paired draw when sampling from every id (no top-k)


@dataclass(frozen=True)
class Coupling:
    """Paired draws (module doc): ``rows (B,)`` bool, the samples whose ``pairs`` are drawn jointly;
    ``pairs``: ``(part index a, part index b, W (K, K) float32 >= 0)``; ``scale`` >= 0 (0 = independent)."""

    rows: torch.Tensor
    pairs: tuple
    scale: float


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

    def __init__(self, model: ParCoTransformer, precision: str = "fp32", stacked: bool | None = None,
                 backend: str = "torch"):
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
        self._parts, self._lin, self._per_part_built = parts, lin, False
        self.ln_f = [_ln(p.ln_f) for p in parts]
        self.head = [_fp32_linear(p.head) for p in parts]
        self.offsets = torch.arange(cfg.n_parts, device=self.pos.device) * cfg.vocab_size
        # stacked layout: the parts' same-shaped weights of every layer stacked once, (P, in, out),
        # so a layer runs as one batched matmul per weight and one LayerNorm / GELU / attention call
        # over the (P, rows, d) activations (int8 has no batched fbgemm kernel: per part)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        stackable = precision != "int8" or backend == "native"     # (native int8: packed, stacked)
        self.stacked = stackable if stacked is None else (stacked and stackable)
        self.kernels = native.kernels() if backend == "native" else None
        if backend == "native" and not _native_fits(model, precision, self.stacked, self.kernels):
            raise ValueError(f"the native backend cannot run this plan ({precision}, stacked={self.stacked}, "
                             f"kernels: {native.status()}); use backend='torch'")
        self.backend = backend
        self._stacked_built = False
        if self.kernels is not None:
            self._pack_native(parts, precision)
        elif self.stacked:
            self._stack(parts, precision)
        else:
            self._build_per_part()

    def _build_per_part(self) -> None:
        """Per-part block and FuseMLP weights in this precision: the per-part layout, and the fallback
        of a stacked plan for steps with dropout (built on the first such step, so a stacked bf16 plan
        holds no second set of converted copies)."""
        cfg, parts, lin = self.cfg, self._parts, self._lin
        self.blocks = [[(_ln(p.blocks[i].ln1), lin(p.blocks[i].attn.qkv), lin(p.blocks[i].attn.proj),
                         _ln(p.blocks[i].ln2), lin(p.blocks[i].mlp["fc"]), lin(p.blocks[i].mlp["proj"]))
                        for p in parts] for i in range(cfg.n_layers)]
        self.coord = [None] + [[(_ln(p.coord[str(i)].ln), [lin(f) for f in p.coord[str(i)].fuse]) for p in parts]
                               for i in range(1, cfg.n_layers)] if cfg.fuse else None
        self._per_part_built = True

    def _stack(self, parts, precision: str) -> None:
        wdt = torch.bfloat16 if precision == "bf16" else torch.float32

        def lin(w, b, dt=wdt):                                                   # w (P, in, out)
            return w.to(dt).contiguous(), None if b is None else b.float()[:, None]

        def ln(w, b, eps):
            return w[:, None], b[:, None], eps

        self.s_blocks, self.s_coord, self.s_ln_f, self.s_head = _stacked_weights(self.cfg, parts, lin, ln)
        P = self.cfg.n_parts
        self.others = torch.tensor([[q for q in range(P) if q != p] for p in range(P)], device=self.pos.device)
        self._stacked_built = True

    def _pack_native(self, parts, precision: str) -> None:
        """The stacked layout's weights packed for the native kernels (``parco.native``): the same
        (P, in, out) matrices cut into contiguous column blocks; LayerNorms as (P, d); heads float32."""
        wdt = {"fp32": torch.float32, "bf16": torch.bfloat16, "int8": torch.int8}[precision]

        def lin(w, b, dt=wdt):
            return native.pack(w, b, dt)

        def ln(w, b, eps):
            return w.float().contiguous(), b.float().contiguous(), float(eps)

        self.n_blocks, self.n_coord, self.n_ln_f, self.n_head = _stacked_weights(self.cfg, parts, lin, ln)
        self._calls: dict = {}    # (layer, part slice) -> native.LayerArgs

    def step_backend(self, rows: int) -> str:
        """The ops a dropout-free step of ``rows`` rows (batch x new positions) runs: ``"native"`` or
        ``"torch"`` (a native bf16 plan from ``NATIVE_BF16_MAX_ROWS`` rows)."""
        if self.kernels is None or (self.precision == "bf16" and rows >= NATIVE_BF16_MAX_ROWS):
            return "torch"
        return "native"

    def new_cache(self, batch: int) -> list[torch.Tensor]:
        """Keys and values per layer: ``(2, P, B, H, block_size, head_dim)`` float32, left
        uninitialised (a step writes positions ``pos..pos+n-1`` before attention reads ``..pos+n-1``)."""
        cfg = self.cfg
        shape = (2, cfg.n_parts, batch, cfg.n_heads, cfg.block_size, cfg.head_dim)
        return [torch.empty(shape, device=self.pos.device) for _ in range(cfg.n_layers)]

    @staticmethod
    def keep(cache: list[torch.Tensor], rows: torch.Tensor) -> None:
        """Keep only the batch rows where ``rows`` (B,) bool is set."""
        for i, kv in enumerate(cache):
            cache[i] = kv[:, :, rows].contiguous()   # (the native kernels index it as contiguous)

    def step(self, tok: torch.Tensor | None, cond: torch.Tensor | None, cache, pos: int,
             dropout: float = 0.0) -> torch.Tensor:
        """Positions ``pos .. pos+n-1``: the condition token (``pos == 0``, ``cond (B, cond_dim)``,
        n = 1; with ``tok (B, P, m)`` too, those ids follow it at positions 1..m, n = 1 + m) or the
        ids ``tok (B, P, n)``. Writes their keys/values into ``cache``; returns logits
        ``(B, P, n, K+1)`` float32."""
        cfg = self.cfg
        P, d = cfg.n_parts, cfg.d_model
        if pos == 0:
            cond = cond.float()
            xs = [f(cond) + self.pos[0] for f in self.cond]               # P x (B, d)
            B, n = cond.shape[0], 1
            if tok is not None and tok.shape[2]:                          # ids at positions 1..m after it
                m = tok.shape[2]
                x = F.embedding((tok + self.offsets[:, None]).transpose(0, 1), self.tok) + self.pos[1:1 + m]
                xs = [torch.cat([c[:, None], t], 1).reshape(B * (1 + m), d) for c, t in zip(xs, x.unbind(0))]
                n = 1 + m
        else:
            B, _, n = tok.shape
            x = F.embedding((tok + self.offsets[:, None]).transpose(0, 1), self.tok) + self.pos[pos:pos + n]
            xs = [t.reshape(B * n, d) for t in x.unbind(0)]               # P x (B*n, d), rows (b, t)
        if pos + n > cfg.block_size:
            raise ValueError(f"positions up to {pos + n} exceed block_size {cfg.block_size}")
        mask = None
        if n > 1:  # new positions see the cache and the causal part of themselves
            mask = torch.ones(n, pos + n, dtype=torch.bool, device=self.pos.device).tril(diagonal=pos)
        if self.stacked and not dropout:
            return self._step_stacked(torch.stack(xs), B, n, pos, mask, cache)
        if not self._per_part_built:           # before any part thread reads them
            with torch.no_grad():
                self._build_per_part()
        src: list = [None] * P   # layer 0 has no coordination step; each layer hands the next its input
        logits: list[torch.Tensor | None] = [None] * P
        # int8 matmuls on few rows are cheap enough that the threads' hand-offs cost more than
        # they gain (measured: B = 1 int8 39 ms/step on one thread, 55 ms split over two)
        split = self.precision != "int8" or B * n >= 8
        args = (B, n, pos, mask, dropout, cache)
        for i in range(cfg.n_layers):
            new: list[torch.Tensor | None] = [None] * P
            nxt: list[torch.Tensor | None] = [None] * P

            def run(group, i=i, xs=xs, src=src, new=new, nxt=nxt):
                for p in group:
                    new[p] = x = self._part_layer(i, p, xs[p], src, *args)
                    if i + 1 < cfg.n_layers:
                        nxt[p] = self._coord_input(x, i + 1, p)
                    else:
                        head_ln = self.ln_f[p]
                        logits[p] = self.head[p](F.layer_norm(x, (d,), *head_ln)).view(B, n, -1)

            _run_groups(run, P, split)
            xs, src = new, nxt
        return torch.stack(logits, 1)

    # ----- stacked layout: (P, rows, d) activations, one op per layer for all parts ------------
    def _mm(self, x: torch.Tensor, wb, sl: slice) -> torch.Tensor:
        w, b = wb
        w = w[sl]
        if w.dtype != torch.float32:
            y = torch.bmm(x.to(w.dtype), w).float()
            return y if b is None else y.add_(b[sl])
        return torch.bmm(x, w) if b is None else torch.baddbmm(b[sl], x, w)

    @staticmethod
    def _lns(x: torch.Tensor, norm, sl: slice) -> torch.Tensor:
        w, b, eps = norm
        return torch.addcmul(b[sl], F.layer_norm(x, x.shape[-1:], eps=eps), w[sl])

    def _src_stacked(self, x: torch.Tensor, layer: int, sl: slice) -> torch.Tensor | None:
        if self.s_coord is None or layer >= self.cfg.n_layers:
            return None
        if self.cfg.fuse_variant == "paper":
            return x
        return self._lns(x, self.s_coord[layer][0], sl)

    def _step_stacked(self, x: torch.Tensor, B: int, n: int, pos: int, mask, cache) -> torch.Tensor:
        cfg = self.cfg
        P, last = cfg.n_parts, cfg.n_layers - 1
        workers = min(getattr(_LOCAL, "workers", 1), P)
        bounds = [round(g * P / workers) for g in range(workers + 1)]
        slices = [slice(bounds[g], bounds[g + 1]) for g in range(workers)]
        native_step = self.step_backend(B * n) == "native"
        if self.kernels is not None and not native_step and not self._stacked_built:
            with torch.no_grad():      # a native bf16 plan's first many-row step (before the threads start)
                self._stack(self._parts, self.precision)
        if native_step:                # one C call per step and slice (native.Kernels.layers)
            return self._step_native(x, B, n, pos, cache, slices)

        def run_layer(i, sl, x, src):
            y = self._layer_stacked(i, sl, x, src, B, n, pos, mask, cache)
            if i == last:
                return self._head_stacked(y, sl), None
            return y, self._src_stacked(y, i + 1, sl)
        src = None      # layer 0 has no coordination step; each layer returns the next one's input
        for i in range(cfg.n_layers):
            outs: list = [None] * workers

            def run(g, i=i, x=x, src=src):
                sl = slices[g]
                outs[g] = run_layer(i, sl, x[sl] if workers > 1 else x, src)

            if workers > 1:
                _run_groups(lambda gs: [run(g) for g in gs], workers)   # one slice per worker
                x = torch.cat([o[0] for o in outs])
                src = None if outs[0][1] is None else torch.cat([o[1] for o in outs])
            else:
                run(0)
                x, src = outs[0]
        return x.view(P, B, n, -1).transpose(0, 1)

    def _step_native(self, x: torch.Tensor, B: int, n: int, pos: int, cache, slices) -> torch.Tensor:
        """Every layer of a step in one C call per part slice (``native.Kernels.layers``; the slices'
        threads meet between layers in C): layer i reads ``streams[i]`` and the coordination input
        ``srcs[i]`` (every part's), writes ``streams[i + 1]`` and (code variant) ``srcs[i + 1]``."""
        cfg = self.cfg
        P, L = cfg.n_parts, cfg.n_layers
        streams = [x] + [torch.empty_like(x) for _ in range(L)]
        code = self.n_coord is not None and cfg.fuse_variant != "paper"
        srcs = [None] + ([torch.empty_like(x) for _ in range(1, L)] if code else
                         streams[1:L] if self.n_coord is not None else [None] * (L - 1))
        barrier = native.Barrier(n=len(slices))
        heads: list = [None] * len(slices)
        calls = [[(self._layer_call(i, sl), streams[i][sl], srcs[i], cache[i], streams[i + 1][sl],
                   srcs[i + 1][sl] if code and i + 1 < L else None) for i in range(L)] for sl in slices]

        def run(g):
            try:
                self.kernels.layers(calls[g], B, n, pos, barrier)
            except BaseException:
                barrier.failed = 1   # the other slices stop waiting for this one at the barrier
                raise
            heads[g] = self._head_native(streams[L][slices[g]], slices[g])

        if len(slices) > 1:
            # the slices meet at a spinning barrier, so all of one step must run at once: one multi-slice
            # step at a time (concurrent samplers would otherwise fill the shared pool with half steps)
            with _NATIVE_STEP_LOCK:
                _run_groups(lambda gs: [run(g) for g in gs], len(slices))
        else:
            run(0)
        return torch.cat(heads).view(P, B, n, -1).transpose(0, 1)

    def _head_stacked(self, x: torch.Tensor, sl: slice) -> torch.Tensor:
        return self._mm(self._lns(x, self.s_ln_f, sl), self.s_head, sl)

    def _layer_stacked(self, i: int, sl: slice, x: torch.Tensor, src, B: int, n: int, pos: int,
                       mask, cache) -> torch.Tensor:
        """Coordination step (i >= 1) and block i of the parts ``sl`` on ``x (Ps, B*n, d)``."""
        cfg = self.cfg
        d, H = cfg.d_model, cfg.n_heads
        Ps, M = x.shape[0], x.shape[1]
        if i and self.s_coord is not None:
            norm, fuse = self.s_coord[i]
            y = src[self.others[sl]].permute(0, 2, 1, 3).reshape(Ps, M, -1)   # (Ps, M, (P-1) d)
            for f in fuse:
                y = F.gelu(self._mm(y, f, sl))
            if cfg.fuse_variant == "paper":
                x = self._lns(torch.add(x, y, alpha=cfg.alpha), norm, sl)
            else:
                x = torch.add(src[sl], y, alpha=cfg.alpha)
        ln1, qkv, proj, ln2, fc, fc2 = self.s_blocks[i]
        h = self._mm(self._lns(x, ln1, sl), qkv, sl).view(Ps, B, n, 3, H, d // H)
        kv = cache[i][:, sl]                                                   # (2, Ps, B, H, T, hd)
        kv[:, :, :, :, pos:pos + n] = h[:, :, :, 1:].permute(3, 0, 1, 4, 2, 5)
        q = h[:, :, :, 0].permute(0, 1, 3, 2, 4).reshape(Ps * B, H, n, d // H)
        y = F.scaled_dot_product_attention(q, kv[0, :, :, :, :pos + n].flatten(0, 1),
                                           kv[1, :, :, :, :pos + n].flatten(0, 1), attn_mask=mask)
        y = self._mm(y.view(Ps, B, H, n, d // H).permute(0, 1, 3, 2, 4).reshape(Ps, M, d), proj, sl)
        x = x + y
        y = self._mm(F.gelu(self._mm(self._lns(x, ln2, sl), fc, sl)), fc2, sl)
        return x + y

    # ----- native kernels: the stacked layout's ops, one C call per step over the parts ``sl`` ----
    def _layer_call(self, i: int, sl: slice):
        """The fixed arguments of layer i over the parts ``sl`` (built once per plan and slice)."""
        key = (i, sl.start, sl.stop)
        a = self._calls.get(key)
        if a is None:
            cfg = self.cfg
            nxt = None
            if self.n_coord is not None and i + 1 < cfg.n_layers and cfg.fuse_variant != "paper":
                nxt = self.n_coord[i + 1][0]
            a = self._calls[key] = native.layer_args(
                cfg.n_parts, sl.start, sl.stop - sl.start, cfg.n_heads, self.n_blocks[i],
                self.n_coord[i] if i and self.n_coord is not None else None, nxt, cfg.alpha,
                cfg.fuse_variant == "paper")
        return a

    def _head_native(self, x: torch.Tensor, sl: slice) -> torch.Tensor:
        k = self.kernels
        return k.gemm(k.layernorm(x, *self.n_ln_f, sl.start), self.n_head, sl.start)

    def _coord_input(self, x: torch.Tensor, layer: int, p: int) -> torch.Tensor | None:
        """What part p contributes to the coordination before ``layer``: its normalised stream
        (code variant) or the raw stream (paper variant); None without coordination."""
        if self.coord is None or layer >= self.cfg.n_layers:
            return None
        if self.cfg.fuse_variant == "paper":
            return x
        return F.layer_norm(x, (self.cfg.d_model,), *self.coord[layer][p][0])

    def _part_layer(self, i: int, p: int, x: torch.Tensor, src: list, B: int, n: int, pos: int,
                    mask: torch.Tensor | None, dropout: float, cache) -> torch.Tensor:
        """Coordination step (i >= 1) and block i of part p on ``x (B*n, d)``."""
        cfg = self.cfg
        d, H = cfg.d_model, cfg.n_heads
        if i and self.coord is not None:
            norm, fuse = self.coord[i][p]
            y = torch.cat(src[:p] + src[p + 1:], 1)
            for f in fuse:
                y = F.gelu(f(y))
            if cfg.fuse_variant == "paper":
                x = F.layer_norm(torch.add(x, y, alpha=cfg.alpha), (d,), *norm)
            else:
                x = torch.add(src[p], y, alpha=cfg.alpha)
        ln1, qkv, proj, ln2, fc, fc2 = self.blocks[i][p]
        h = qkv(F.layer_norm(x, (d,), *ln1)).view(B, n, 3, H, d // H)
        kv = cache[i][:, p]
        kv[:, :, :, pos:pos + n] = h[:, :, 1:].permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(h[:, :, 0].transpose(1, 2), kv[0, :, :, :pos + n],
                                           kv[1, :, :, :pos + n], attn_mask=mask, dropout_p=dropout)
        y = proj(y.transpose(1, 2).reshape(B * n, d))
        x = x + (F.dropout(y, dropout) if dropout else y)
        y = fc2(F.gelu(fc(F.layer_norm(x, (d,), *ln2))))
        return x + (F.dropout(y, dropout) if dropout else y)


# ----- part-parallel execution -------------------------------------------------------------
# On the CPU one small matmul runs on one core (MKL does not split a 0.3-4 MB matrix-vector
# product), so a B = 1 step would stream the weights through one core. Inside ``sample`` the
# parts of every layer are split over ``torch.get_num_threads()`` Python threads (the ops release
# the GIL), each running its ops single-threaded: the same ops (see the module docstring on the
# last bits), all cores reading.
_LOCAL = threading.local()
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()
_NATIVE_STEP_LOCK = threading.Lock()


def _run_groups(run, n_parts: int, split: bool = True) -> None:
    workers = getattr(_LOCAL, "workers", 1)
    if workers <= 1 or not split:
        run(range(n_parts))
        return
    groups = [range(g, n_parts, workers) for g in range(workers)]
    futures = [_POOL.submit(run, g) for g in groups[1:]]
    run(groups[0])
    for f in futures:
        f.result()


def _one_thread() -> None:
    torch.set_num_threads(1)


@contextmanager
def _part_parallel(device: torch.device, n_parts: int):
    """Run the steps inside with the parts split over the intra-op threads (CPU only)."""
    global _POOL
    threads = torch.get_num_threads()
    workers = min(threads, n_parts) if device.type == "cpu" and getattr(_LOCAL, "workers", 1) == 1 else 1
    if workers <= 1:
        yield
        return
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < workers - 1:  # noqa: SLF001 - size check only
            _POOL = ThreadPoolExecutor(max_workers=workers - 1, thread_name_prefix="parco-part",
                                       initializer=_one_thread)
    _LOCAL.workers = workers
    torch.set_num_threads(1)
    try:
        yield
    finally:
        _LOCAL.workers = 1
        torch.set_num_threads(threads)


_PLANS: "weakref.WeakKeyDictionary[ParCoTransformer, dict]" = weakref.WeakKeyDictionary()


def _signature(model: ParCoTransformer) -> tuple:
    return tuple((id(p), p.data_ptr(), p._version, p.dtype, p.device) for p in model.parameters())


_LAYOUT = threading.local()


@contextmanager
def per_part_layout():
    """Plans built and used inside run every part's ops separately (the layout before the stacked
    one; for side-by-side benchmarks). Same results up to float32 rounding."""
    before = getattr(_LAYOUT, "stacked", True)
    _LAYOUT.stacked = False
    try:
        yield
    finally:
        _LAYOUT.stacked = before


def _stacked_weights(cfg, parts, lin, ln) -> tuple:
    """Every layer's same-shaped part weights stacked over the parts: ``lin(w (P, in, out), b (P, out) | None,
    [dtype])`` and ``ln(w (P, d), b (P, d), eps)`` arrange them for one layout. Returns (blocks per layer:
    (ln1, qkv, proj, ln2, fc, fc2); coordination per layer (None for layer 0, or None without it):
    (norm, [fuse...]); ln_f; head in float32)."""
    def lin_of(layers, *dt):
        w = torch.stack([m.weight.detach().t() for m in layers])
        b = None if layers[0].bias is None else torch.stack([m.bias.detach() for m in layers])
        return lin(w, b, *dt)

    def ln_of(norms):
        return ln(torch.stack([m.weight.detach() for m in norms]), torch.stack([m.bias.detach() for m in norms]),
                  norms[0].eps)

    blocks = []
    for i in range(cfg.n_layers):
        bl = [p.blocks[i] for p in parts]
        blocks.append((ln_of([b.ln1 for b in bl]), lin_of([b.attn.qkv for b in bl]), lin_of([b.attn.proj for b in bl]),
                       ln_of([b.ln2 for b in bl]), lin_of([b.mlp["fc"] for b in bl]),
                       lin_of([b.mlp["proj"] for b in bl])))
    coord = None
    if cfg.fuse:
        n_fuse = len(parts[0].coord["1"].fuse) if cfg.n_layers > 1 else 0
        coord = [None] + [(ln_of([p.coord[str(i)].ln for p in parts]),
                           [lin_of([p.coord[str(i)].fuse[j] for p in parts]) for j in range(n_fuse)])
                          for i in range(1, cfg.n_layers)]
    return blocks, coord, ln_of([p.ln_f for p in parts]), lin_of([p.head for p in parts], torch.float32)


def _native_fits(model: ParCoTransformer, precision: str, stacked: bool, kernels) -> bool:
    """Whether the native kernels can run a plan: stacked fp32 / bf16 (AVX512-BF16) / int8
    (AVX512-VNNI), float32 weights on the CPU, even widths (bf16 and int8 pairs)."""
    return (kernels is not None and stacked and kernels.runs(precision) is None
            and (precision != "int8" or _widest_packed_input(model) <= native.I8_MAX_K)
            and model.pos_table.device.type == "cpu"
            and all(p.dtype == torch.float32 for p in model.parameters()) and model.cfg.d_model % 2 == 0)


def guidance_ok(scale) -> bool:
    """The one rule for a classifier-free guidance scale: finite and >= 0 (1 = off)."""
    return isinstance(scale, numbers.Real) and math.isfinite(scale) and scale >= 0


def draw_tokens_ok(n) -> bool:
    """The one rule for ``draw_tokens``: a Python integer >= 0 (not a bool)."""
    return isinstance(n, int) and not isinstance(n, bool) and n >= 0


def _widest_packed_input(model: ParCoTransformer) -> int:
    """The widest input of the matmuls a native plan packs (block and FuseMLP weights; the condition
    projection and the heads stay float32)."""
    return max(m.in_features for name, m in model.named_modules()
               if isinstance(m, torch.nn.Linear) and not name.endswith(("cond_emb", "head")))


def resolve_backend(model: ParCoTransformer, precision: str = "fp32", backend: str | None = None) -> str:
    """The backend a plan of ``model`` in ``precision`` uses: ``backend`` (default ``$PARCO_SAMPLER_BACKEND``,
    else ``"native"``), or ``"torch"`` where the native kernels cannot run it (no compiler, no AVX-512,
    bf16 without AVX512-BF16, int8 without AVX512-VNNI, per-part layout, not on the CPU;
    ``parco.native.status()`` says why)."""
    want = backend if backend is not None else (os.environ.get(BACKEND_ENV, "").strip().lower() or "native")
    if want not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {want!r} (argument or ${BACKEND_ENV})")
    if want == "torch" or precision not in PRECISIONS or model.pos_table.device.type != "cpu":
        return "torch"   # (no kernel build for a plan they could not run)
    stacked = getattr(_LAYOUT, "stacked", True)
    kernels = native.kernels()
    why = None if kernels is None else kernels.runs(precision)
    if why is not None:     # built, but without this precision's instructions: say so once
        native.warn_once(f"precision {precision}", f"parco: {why}; {precision} sampling uses the torch path")
    elif precision == "int8" and kernels is not None and (wide := _widest_packed_input(model)) > native.I8_MAX_K:
        native.warn_once("int8 width", f"parco: native int8 sums hold inputs up to {native.I8_MAX_K} wide, this "
                                       f"model has {wide}; int8 sampling uses the torch path")
        return "torch"
    return "native" if _native_fits(model, precision, stacked, kernels) else "torch"


def decode_plan(model: ParCoTransformer, precision: str = "fp32", backend: str | None = None) -> DecodePlan:
    """The cached plan of ``model`` in ``precision`` (rebuilt when a parameter changed) on ``backend``
    (see ``resolve_backend``)."""
    plans = _PLANS.setdefault(model, {})
    sig = _signature(model)
    stacked = getattr(_LAYOUT, "stacked", True)
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    backend = resolve_backend(model, precision, backend)
    entry = plans.get((precision, stacked, backend))
    if entry is None or entry[0] != sig:
        with torch.no_grad():
            plans[(precision, stacked, backend)] = entry = (sig, DecodePlan(model, precision, stacked, backend))
    return entry[1]


def _choose(logits: torch.Tensor, greedy: bool, top_k: int | None, temperature: float,
            generator: torch.Generator | None, couple: tuple | None = None) -> torch.Tensor:
    """``(B, P, K+1)`` logits -> ``(B, P)`` ids. ``couple``: ``(rows (B,) bool, pairs, scale)`` of a
    :class:`Coupling` for these rows; their pairs are then drawn again jointly (``_paired``)."""
    if greedy:
        return logits.argmax(dim=-1)
    z = _tempered(logits, top_k, temperature)
    probs = torch.softmax(z, dim=-1).reshape(-1, z.shape[-1])
    tok = torch.multinomial(probs, 1, generator=generator).view(z.shape[:-1])
    if couple is not None and bool(couple[0].any()):
        _paired(z, tok, *couple, top_k or MIRROR_CANDIDATES, generator)
    return tok


def _paired(z: torch.Tensor, tok: torch.Tensor, rows: torch.Tensor, pairs, scale: float, n: int,
            generator: torch.Generator | None) -> None:
    """In place: ``tok[rows, a]`` and ``tok[rows, b]`` of every pair drawn from ``p_a(i) p_b(j) (1 + scale W[i, j])``
    over each part's ``n`` most likely ids of the tempered logits ``z`` (ids past the codebook: End, Pad, have
    no kernel entry, W = 0)."""
    zr = z[rows]
    for a, b, w in pairs:
        va, ia = torch.topk(zr[:, a], min(n, z.shape[-1]), dim=-1)          # (R, n) each, -inf past top-k
        vb, ib = torch.topk(zr[:, b], min(n, z.shape[-1]), dim=-1)
        k = w.shape[0]
        wij = w[ia.clamp(max=k - 1)[:, :, None], ib.clamp(max=k - 1)[:, None, :]]
        wij = wij * ((ia < k)[:, :, None] & (ib < k)[:, None, :])
        joint = torch.softmax(va, -1)[:, :, None] * torch.softmax(vb, -1)[:, None, :] * (1 + scale * wij)
        pick = torch.multinomial(joint.reshape(len(joint), -1), 1, generator=generator)[:, 0]
        m = ia.shape[1]
        tok[rows, a] = ia.gather(1, (pick // m)[:, None])[:, 0]
        tok[rows, b] = ib.gather(1, (pick % m)[:, None])[:, 0]


def _tempered(logits: torch.Tensor, top_k: int | None, temperature: float) -> torch.Tensor:
    """The logits categorical sampling draws from: divided by ``temperature``, all but the ``top_k``
    largest set to -inf."""
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0 for categorical sampling, got {temperature}")
    z = logits / temperature
    if top_k is not None:
        if top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        kth = torch.topk(z, min(top_k, z.shape[-1]), dim=-1).values[..., -1:]
        z = z.masked_fill(z < kth, float("-inf"))
    return z


def _choose_mean_stop(logits: torch.Tensor, greedy: bool, top_k: int | None, temperature: float,
                      generator: torch.Generator | None, end: int, couple: tuple | None = None) -> torch.Tensor:
    """The opt-in ``stop="mean"`` rule: one End decision per sample and step; ``(B, P)`` ids, all End or none.

    ``q`` = each part's distribution as the official rule would draw from it (temperature, top-k;
    End masked before ``min_tokens``), ``e = mean over parts of q[End]``. Categorical: the sample stops
    with probability ``e`` (one uniform draw per sample, before the codes); otherwise every part draws
    a code from its logits with End masked out (same temperature and top-k, over the codes).
    Greedy: it stops when ``e > mean over parts of max_code q`` (End beats the parts' greedy codes on
    the part-averaged probability, ties continue; ``q`` at temperature 1); otherwise each part takes its
    best code.
    """
    codes = logits.clone()
    codes[..., end] = float("-inf")
    if greedy:
        q = torch.softmax(logits, dim=-1)
        stop = q[..., end].mean(dim=1) > q.masked_fill(torch.isinf(codes), 0.0).amax(dim=-1).mean(dim=1)
        tok = codes.argmax(dim=-1)
    else:
        e = torch.softmax(_tempered(logits, top_k, temperature), dim=-1)[..., end].mean(dim=1)
        stop = torch.rand(e.shape, generator=generator, device=e.device) < e
        tok = _choose(codes, False, top_k, temperature, generator, couple)
    return tok.masked_fill(stop[:, None], end)


@torch.no_grad()
def sample(model: ParCoTransformer, cond: torch.Tensor, *, greedy: bool = True, top_k: int | None = None,
           temperature: float = 1.0, generator: torch.Generator | None = None, max_tokens: int = 50,
           min_tokens: int = 0, return_logits: bool = False, precision: str = "fp32",
           draft: str | None = None, draft_tokens: int = 16, stop: str = "any",
           backend: str | None = None, guidance: float = 1.0, negative: torch.Tensor | None = None,
           contrast: float = 0.0, coupling: Coupling | None = None,
           draw_guidance: float | None = None, draw_tokens: int | None = None) -> SampleResult:
    """Sample token sequences for a batch of conditions ``cond (B, cond_dim)``.

    ``min_tokens``: End is masked out (logit -inf) at steps ``< min_tokens``; with
    ``min_tokens == max_tokens`` every sample has exactly that length (a requested
    duration; the benchmark's "always 50 tokens"). Returned logits are unmasked.
    ``precision``: ``"fp32"`` (exact), ``"bf16"`` or ``"int8"`` weights (see the module doc).
    ``draft``: greedy only, eval mode: a cheaper precision (``"int8"`` or ``"bf16"``) proposes up
    to ``draft_tokens`` tokens, one ``precision`` pass over all of them verifies (see the module
    doc); the tokens are those of plain greedy sampling in ``precision``.
    ``stop``: ``"any"`` (official, default) or ``"mean"`` (opt-in, one End decision per step from the
    part-averaged End probability; see :func:`_choose_mean_stop`; not with ``draft``). Before ``min_tokens``
    both rules draw the same numbers, so a fixed length (``min_tokens == max_tokens``) gives the same tokens.
    ``backend``: ``"native"`` (default where the kernels build) or ``"torch"`` (see ``resolve_backend``).
    ``guidance``: classifier-free guidance scale ``s`` (1 = off, the official sampler). Every sample also runs
    on the null condition (all zeros) and decides from ``u + s * (c - u)`` (``c``, ``u``: its conditioned and
    null logits; returned logits are these). Only meaningful for a model trained with null conditions
    (``parco train t2m --cond-drop``); costs twice the rows. Not with ``draft``.
    ``negative`` (B, cond_dim) with ``contrast`` ``m`` > 0 (not in the paper; 0 = off): every sample also runs on
    its negative condition and decides from ``u + s * (c - u) + m * (c - n)`` (``n``: its negative logits), i.e. it
    is pushed away from what the negative condition asks for; a row whose negative equals its condition is
    unchanged and runs no extra row. ``parco.model_zoo`` passes the left-right mirrored prompt ("side
    contrast"). One more row per sample whose negative differs.
    ``coupling``: paired draws (a :class:`Coupling` over the ``B`` samples; module doc), categorical sampling only;
    a coupling with no rows, or scale 0, draws exactly what ``None`` draws.
    ``draw_guidance`` ``w`` (module doc "Draw guidance"; categorical sampling with ``top_k``, not with ``draft``):
    the ``top_k`` candidates come from the guided logits, the draw among them weighs them at guidance ``w``
    (returned logits are those weights, -inf outside the candidates); None or ``w == guidance`` is the plain draw.
    ``draw_tokens`` ``n``: the draw guidance weighs the first ``n`` tokens of each sample only (its start, ``4 n``
    frames), later tokens draw plainly; None: every token, 0: none.
    """
    cfg = model.cfg
    if not guidance_ok(guidance) or (guidance != 1.0 and draft is not None):
        raise ValueError(f"guidance must be a finite scale >= 0 (1 = off; not with draft), got {guidance!r}")
    if not guidance_ok(contrast) or (contrast != 0.0 and (draft is not None or negative is None)):
        raise ValueError(f"contrast must be a finite scale >= 0 (0 = off; with a negative condition, not with draft), "
                         f"got {contrast!r}")
    if draw_guidance is not None and (not guidance_ok(draw_guidance) or greedy or draft is not None or not top_k):
        raise ValueError(f"draw_guidance must be a finite scale >= 0 for categorical sampling with top_k (not greedy, "
                         f"not with draft), got {draw_guidance!r} (greedy={greedy}, top_k={top_k})")
    if draw_tokens is not None and not draw_tokens_ok(draw_tokens):
        raise ValueError(f"draw_tokens must be None (every token) or an integer >= 0, got {draw_tokens!r}")
    if draw_guidance is not None and (float(draw_guidance) == float(guidance) or draw_tokens == 0):
        draw_guidance = None                        # the plain draw, bit for bit
    if negative is not None and tuple(negative.shape) != tuple(cond.shape):
        raise ValueError(f"negative must have the shape of cond {tuple(cond.shape)}, got {tuple(negative.shape)}")
    if stop not in ("any", "mean") or (stop == "mean" and draft is not None):
        raise ValueError(f"stop must be 'any' or 'mean' (and 'any' with draft), got {stop!r}")
    if cond.ndim != 2 or cond.shape[1] != cfg.cond_dim:
        raise ValueError(f"cond must be (B, {cfg.cond_dim}), got {tuple(cond.shape)}")
    couple = _check_coupling(coupling, cond.shape[0], cfg, greedy or draft is not None)
    if not 0 <= max_tokens <= cfg.max_tokens:
        raise ValueError(f"max_tokens must be in 0..{cfg.max_tokens}, got {max_tokens}")
    if not 0 <= min_tokens <= max_tokens:
        raise ValueError(f"min_tokens must be in 0..max_tokens ({max_tokens}), got {min_tokens}")
    # part-parallel threads only without dropout (dropout masks would be drawn in thread order)
    parallel = _part_parallel(cond.device if not (model.training and cfg.dropout) else torch.device("meta"),
                              cfg.n_parts)
    with parallel:
        if draft is not None:
            return _sample_with_draft(model, cond, precision, draft, draft_tokens, max_tokens, min_tokens,
                                      return_logits, greedy, backend)
        # a negative equal to its condition adds exactly 0: no row for it (e.g. a prompt that names no side)
        has = (negative != cond).any(dim=1) if contrast else None
        return _sample(model, cond, greedy, top_k, temperature, generator, max_tokens, min_tokens,
                       return_logits, precision, stop, backend, guidance, negative, contrast,
                       has if has is not None and bool(has.any()) else None, couple, draw_guidance,
                       draw_tokens)


def _check_coupling(coupling: Coupling | None, batch: int, cfg, greedy: bool) -> tuple | None:
    """``(rows, pairs, scale)`` of a coupling that draws anything (None for none, no rows or scale 0), checked."""
    if coupling is None:
        return None
    rows = coupling.rows
    if not isinstance(rows, torch.Tensor) or rows.dtype != torch.bool or tuple(rows.shape) != (batch,):
        raise ValueError(f"coupling.rows must be a ({batch},) bool tensor, got {getattr(rows, 'shape', rows)!r}")
    if not guidance_ok(coupling.scale):
        raise ValueError(f"coupling.scale must be a finite number >= 0, got {coupling.scale!r}")
    for a, b, w in coupling.pairs:
        if not (0 <= a < cfg.n_parts and 0 <= b < cfg.n_parts and a != b):
            raise ValueError(f"coupling pair ({a}, {b}) must name two different parts of 0..{cfg.n_parts - 1}")
        if tuple(w.shape) != (cfg.codebook_size, cfg.codebook_size) or bool((w < 0).any()):
            raise ValueError(f"coupling kernel of pair ({a}, {b}) must be ({cfg.codebook_size}, "
                             f"{cfg.codebook_size}) and >= 0, got {tuple(w.shape)}")
    if not coupling.scale or not coupling.pairs or not bool(rows.any()):
        return None
    if greedy:
        raise ValueError("coupling (paired draws) is for categorical sampling; greedy decoding takes each "
                         "part's argmax")
    return rows, tuple((a, b, w.float()) for a, b, w in coupling.pairs), float(coupling.scale)


def _sample(model, cond, greedy, top_k, temperature, generator, max_tokens, min_tokens, return_logits, precision,
            stop="any", backend=None, guidance=1.0, negative=None, contrast=0.0, has=None, couple=None, draw=None,
            draw_tokens=None):
    cfg = model.cfg
    plan = decode_plan(model, precision, backend)
    drop = cfg.dropout if model.training else 0.0
    B, P, dev = cond.shape[0], cfg.n_parts, cond.device
    guided = guidance != 1.0 or draw is not None        # draw (draw guidance) needs the null rows too
    # rows [cond; null (guided); negative of the samples in `has` (contrast)]: the extra rows follow their sample's
    # tokens; `has` (None: no negative rows) marks, per active sample, whether it has one
    extra = ([torch.zeros_like(cond)] if guided else []) + ([negative[has]] if has is not None else [])
    cond = torch.cat([cond, *extra])
    copies, plain = 1 + guided, not extra

    def step(tok, pos):
        n = B if tok is None else tok.shape[0]                           # active samples
        if tok is not None and not plain:
            tok = torch.cat([tok] * copies + ([tok[has]] if has is not None else []))
        z = plan.step(tok, cond if tok is None else None, cache, pos, drop)[:, :, 0]
        if plain:
            return z
        c, u = z[:n], z[n:2 * n]

        def guided_by(scale):
            out = u + scale * (c - u) if guided else c.clone()
            if has is not None:
                out[has] = out[has] + contrast * (c[has] - z[copies * n:])
            return out

        out = guided_by(guidance)
        if draw is None or (draw_tokens is not None and pos >= draw_tokens):   # pos: the index of the token drawn
            return out
        # the top_k candidates of the guided logits, weighed at the draw's scale (ties at the k-th value stay in)
        kth = out.topk(min(top_k, out.shape[-1]), dim=-1).values[..., -1:]
        return guided_by(draw).masked_fill(out < kth, float("-inf"))

    cache = plan.new_cache(cond.shape[0])
    logits = step(None, 0)                                                # (B_active, P, K+1)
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
        pair = None if couple is None else (couple[0][active], *couple[1:])   # the running samples' rows
        if stop == "any" or k < min_tokens:       # both rules draw the same while End is masked
            tok = _choose(logits, greedy, top_k, temperature, generator, pair)
        else:
            tok = _choose_mean_stop(logits, greedy, top_k, temperature, generator, cfg.end_id, pair)
        ended = (tok == cfg.end_id).any(dim=1)
        lengths[active[ended]] = k
        live = ~ended
        out[active[live], :, k] = tok[live]
        if not bool(live.any()) or k + 1 == max_tokens:
            break
        if bool(ended.any()):  # drop finished samples from the batch and the cache
            active, tok = active[live], tok[live]
            plan.keep(cache, torch.cat([live] * copies + ([live[has]] if has is not None else [])))
            has = has[live] if has is not None else None
        logits = step(tok[:, :, None], k + 1)
    l_max = int(lengths.max()) if B else 0
    out = out[:, :, :l_max]
    all_logits = kept[:, :, :steps] if kept is not None else None
    return SampleResult(out, lengths, model.part_names, all_logits)


_DRAFT = threading.local()


@contextmanager
def draft_stats():
    """Counts over the draft-decoding calls inside (this thread): ``{"rounds": verify passes over
    proposals, "proposed": draft tokens proposed, "accepted": proposals equal to the verified token}``;
    ``accepted / rounds`` is the mean acceptance per round (a batch counts a position as accepted
    where every row's proposal was)."""
    stats = {"rounds": 0, "proposed": 0, "accepted": 0}
    before = getattr(_DRAFT, "stats", None)
    _DRAFT.stats = stats
    try:
        yield stats
    finally:
        _DRAFT.stats = before


def _sample_with_draft(model: ParCoTransformer, cond: torch.Tensor, precision: str, draft: str, draft_tokens: int,
                       max_tokens: int, min_tokens: int, return_logits: bool, greedy: bool,
                       backend: str | None = None) -> SampleResult:
    """Greedy decoding verified in ``precision`` with proposals from the ``draft`` precision.

    Invariant at the top of a round: token k of every running row is decided, and both caches
    hold exactly the inputs up to token k-1 (positions 0..k). The draft proposes tokens
    k+1..k+g from its own cache; one verify pass feeds [token k, proposals k+1..k+g-1] at
    positions k+1..k+g and yields the verified logits of tokens k+1..k+g. The first round
    (k = -1) starts at the condition: the draft proposes tokens 0..g-1, and one verify pass
    feeds [condition, proposals 0..g-2] at positions 0..g-1 (no pass of its own for the
    condition, which saves one full read of the verify weights per sample). Tokens are decided
    from the verified logits in order; the round ends after the first token that differs from
    the proposal in any running row (the caches are then valid up to it, as the invariant
    requires; later cache positions are overwritten before they are read)."""
    cfg = model.cfg
    if not greedy:
        raise ValueError("draft decoding is greedy only; use greedy=True or draft=None")
    if model.training:
        raise ValueError("draft decoding needs the model in eval mode (no dropout)")
    if draft not in PRECISIONS or draft == precision:
        raise ValueError(f"draft must be a precision of {PRECISIONS} other than {precision!r}, got {draft!r}")
    if draft_tokens < 1:
        raise ValueError(f"draft_tokens must be >= 1, got {draft_tokens}")
    verify, propose = decode_plan(model, precision, backend), decode_plan(model, draft, backend)
    stats = getattr(_DRAFT, "stats", None)
    B, P, dev, end = cond.shape[0], cfg.n_parts, cond.device, cfg.end_id
    cache_v, cache_d = verify.new_cache(B), propose.new_cache(B)
    lengths = torch.full((B,), max_tokens, dtype=torch.long, device=dev)
    out = torch.full((B, P, max_tokens), cfg.pad_id, dtype=torch.long, device=dev)
    kept = torch.zeros(B, P, max_tokens, cfg.n_outputs, device=dev) if return_logits else None
    active = torch.arange(B, device=dev)
    steps = 0
    if max_tokens == 0:
        return SampleResult(out[:, :, :0], lengths, model.part_names, kept)
    proposals: list[torch.Tensor] = []
    pending = torch.empty(B, P, 0, cfg.n_outputs, device=dev)
    k, tok = -1, None                     # tok None: the round starts at the condition (token 0)
    while True:
        for j in range(pending.shape[2]):                               # decide tokens k+1, k+2, ...
            k += 1
            steps = k + 1
            logits = pending[:, :, j]
            if kept is not None:
                kept[active, :, k] = logits
            if k < min_tokens:
                logits = logits.clone()
                logits[..., end] = float("-inf")
            tok = logits.argmax(dim=-1)
            if stats is not None and j < len(proposals) and bool(torch.equal(tok, proposals[j])):
                stats["accepted"] += 1
            ended = (tok == end).any(dim=1)
            lengths[active[ended]] = k
            live = ~ended
            out[active[live], :, k] = tok[live]
            if not bool(live.any()) or k + 1 == max_tokens:
                l_max = int(lengths.max())
                return SampleResult(out[:, :, :l_max], lengths, model.part_names,
                                    kept[:, :, :steps] if kept is not None else None)
            same = j < len(proposals) and bool(torch.equal(tok[live], proposals[j][live]))
            if bool(ended.any()):
                active, tok = active[live], tok[live]
                pending, proposals = pending[live], [t[live] for t in proposals]
                verify.keep(cache_v, live)
                propose.keep(cache_d, live)
            if not same:
                break
        # round: propose tokens k+1..k+g from token k, then verify them in one pass
        g = min(draft_tokens, max_tokens - 1 - k)
        proposals, inp = [], tok
        for j in range(g):
            dl = propose.step(None if inp is None else inp[:, :, None], cond if inp is None else None, cache_d,
                              k + 1 + j)[:, :, 0]
            if k + 1 + j < min_tokens:
                dl[..., end] = float("-inf")
            inp = dl.argmax(dim=-1)
            proposals.append(inp)
            if bool((inp == end).any()):
                break
        if tok is None:    # the first round: the condition and proposals 0..g-2 in one pass, tokens 0..g-1
            feed = torch.stack(proposals[:-1], dim=2) if len(proposals) > 1 else None
            pending = verify.step(feed, cond, cache_v, 0)
        else:
            feed = torch.stack([tok] + proposals[:-1], dim=2)             # (B, P, g)
            pending = verify.step(feed, None, cache_v, k + 1)              # tokens k+1 .. k+g
        if stats is not None:
            stats["rounds"] += 1
            stats["proposed"] += len(proposals)


__all__ = ["sample", "SampleResult", "Coupling", "MIRROR_CANDIDATES", "draw_tokens_ok",
           "DecodePlan", "decode_plan", "resolve_backend", "per_part_layout", "draft_stats",
           "PRECISIONS",
           "BACKENDS", "BACKEND_ENV", "OFFICIAL_EMPTY_CODE"]
