"""Sampler benchmark: KV-cached ``parco.sampling.sample`` vs a full-recompute reference.

Paper preset, random weights (seed 0), random conditions, End masked so every motion
has 50 tokens per part (200 frames), like the reference measurement of the official
sampler (reference §11: ~7.0 s per motion at B = 1 on a 2-core CPU). Prints a table:
parameter counts, then per mode seconds per motion, speed-up over the full-recompute
reference run in the same process, tokens/s (part tokens: 6 per step), peak RSS, and
whether the greedy tokens equal the fp32 reference's. "CPU s" is process CPU time (both
threads), less sensitive to other load than wall time.

    python benchmarks/sampler.py [--threads 2] [--repeats 3] [--stat median|min] [--batches 1,32] [--drafts int8,bf16]
                                 [--draft-tokens 8,32] [--backends native,torch] [--quick] [--per-part]
                                 [--module-reference]

**The reference** (the speed-ups divide its time): ``full recompute fp32 (stacked)``, the
whole prefix through the torch stacked plan at every step (one batched matmul per weight
and layer for all parts, the parts split over the threads like the sampler's; no cache),
i.e. the official scheme at its fastest here, not the per-part module forward (about twice
as slow; ``--module-reference`` adds that row too, with its own speed-up column value).

Modes (``parco.sampling.sample``), each on every backend of ``--backends`` (``native``: the C
kernels of ``parco.native``; ``torch``: torch ops): ``KV cache fp32|bf16|int8`` (weights in
that precision) and ``KV fp32, X draft`` (greedy draft decoding: X proposes up to 16 tokens
(``--draft-tokens``: other lengths, rows ``k=N``), one fp32 pass verifies them, so the tokens
are the fp32 ones by construction; ``accepted/round`` is the mean number of draft tokens the
fp32 pass accepted per round, ``parco.sampling.draft_stats``, with the rounds in brackets). ``--per-part`` adds ``KV fp32|bf16 per-part plan``: the torch plan layout
before the stacked one (``per_part_layout``). The "backend" column is the one that ran.

``--quick`` uses the small preset (for a smoke test). Timings are wall-clock medians (``--stat min``:
minima, wall and CPU separately)
(the B > 1 full-recompute reference runs once, without warm-up: it takes minutes); on a
shared machine they vary with other load (the script prints the load average).

OpenMP: unless set, ``OMP_WAIT_POLICY=PASSIVE`` is exported before torch loads. With the
default spinning workers, a 2-thread pool on a CPU shared with other processes stalls
every small op (measured: GELU on 320 values 20 ms instead of 0.015 ms), which hits the
many small ops of a KV-cached step far harder than the big ones of a full recompute.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402  (after the OpenMP setting)

from contextlib import nullcontext  # noqa: E402

from parco import native  # noqa: E402
from parco.config import TransformerConfig, VQConfig  # noqa: E402
from parco.sampling import PRECISIONS, _part_parallel, decode_plan, draft_stats, per_part_layout, sample  # noqa: E402
from parco.transformer import ParCoTransformer  # noqa: E402
from parco.vqvae import ParCoVQVAE  # noqa: E402


@torch.no_grad()
def reference_sample(model: ParCoTransformer, cond: torch.Tensor, n_tokens: int) -> torch.Tensor:
    """Greedy, full prefix through the per-part modules at every step (the official scheme), End masked."""
    B, P = cond.shape[0], model.cfg.n_parts
    idx = torch.zeros(B, P, 0, dtype=torch.long)
    for _ in range(n_tokens):
        logits = model(idx, cond)[:, :, -1].clone()
        logits[..., model.cfg.end_id] = float("-inf")
        idx = torch.cat([idx, logits.argmax(-1)[:, :, None]], dim=2)
    return idx


@torch.no_grad()
def stacked_reference_sample(model: ParCoTransformer, cond: torch.Tensor, n_tokens: int) -> torch.Tensor:
    """Greedy, full prefix at every step through the torch stacked plan (no cache kept: a fresh
    one per step, filled by one pass over all positions), parts split over the threads like the
    sampler's; End masked. The fair full-recompute reference of the table."""
    plan = decode_plan(model, "fp32", backend="torch")
    B, P = cond.shape[0], model.cfg.n_parts
    idx = torch.zeros(B, P, 0, dtype=torch.long)
    with _part_parallel(cond.device, P):
        for k in range(n_tokens):
            cache = plan.new_cache(B)
            logits = plan.step(None, cond, cache, 0)
            if k:
                logits = plan.step(idx, None, cache, 1)
            logits = logits[:, :, -1].clone()
            logits[..., model.cfg.end_id] = float("-inf")
            idx = torch.cat([idx, logits.argmax(-1)[:, :, None]], dim=2)
    return idx


def timed(fn, repeats: int, warmup: bool = True, stat=statistics.median):
    if warmup:
        fn()
    times, cpu, out = [], [], None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return stat(times), stat(cpu), out


def weight_mb_per_step(model: ParCoTransformer, precision: str) -> float:
    """Weight bytes one decode step reads: block and FuseMLP matmul weights in ``precision``,
    heads, biases and LayerNorms in fp32 (the condition projection runs once per sample)."""
    size = {"fp32": 4, "bf16": 2, "int8": 1}[precision]
    total = 0
    for part in model.parts.values():
        for name, p in part.named_parameters():
            if name.startswith("cond_emb") or name.startswith("tok_emb"):
                continue
            matmul = p.ndim == 2 and not name.startswith("head")
            total += p.numel() * (size if matmul else 4)
    return total / 1e6


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stat", choices=("median", "min"), default="median",
                    help="statistic of the repeats (min: the run least disturbed by other load on a shared machine)")
    ap.add_argument("--batches", default="1,32", help="comma-separated batch sizes")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--per-part", action="store_true",
                    help="also time the per-part plan layout (the one before the stacked plan) in the same run")
    ap.add_argument("--drafts", default="int8,bf16", help="draft precisions for fp32-verified draft decoding ('' = none)")
    ap.add_argument("--draft-tokens", default="16",
                    help="comma-separated draft lengths (tokens proposed per fp32 verify pass) to time")
    ap.add_argument("--backends", default="native,torch", help="sampler backends to time side by side")
    ap.add_argument("--module-reference", action="store_true",
                    help="also time the full recompute through the per-part modules (the official code's structure)")
    args = ap.parse_args()
    backends = [b for b in args.backends.split(",") if b]
    stat = {"median": statistics.median, "min": min}[args.stat]
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    preset = "small" if args.quick else "paper"
    cfg = TransformerConfig.preset(preset)
    model = ParCoTransformer(cfg).eval()
    vq = ParCoVQVAE(VQConfig.preset(preset), "humanml3d")
    n = cfg.max_tokens
    counts, vqc = model.parameter_counts(), vq.parameter_counts()
    print(f"preset {preset}, torch {torch.__version__}, threads {args.threads}, "
          f"load average {os.getloadavg()[0]:.2f} (other processes share the CPU)")
    print(f"transformer: {counts['total']:,} = {counts['trainable']:,} trainable + {counts['fixed']:,} fixed pos values")
    print(f"VQ-VAEs: {vqc['learnable']:,} learnable + {vqc['codebook']:,} codebook values")
    print(f"native decode kernels: {native.status()}")
    for precision in PRECISIONS:   # build (and cache) every plan before timing
        for backend in backends:
            decode_plan(model, precision, backend)
    decode_plan(model, "fp32", "torch")   # the reference's
    if args.per_part:
        with per_part_layout():
            for precision in ("fp32", "bf16"):
                decode_plan(model, precision, "torch")
    rows = []
    for B in (int(b) for b in args.batches.split(",")):
        cond = torch.randn(B, cfg.cond_dim)
        reps = 1 if B > 1 else args.repeats   # the B > 1 references take minutes: once, no warm-up
        t_ref, c_ref, ref = timed(lambda: stacked_reference_sample(model, cond, n), reps, B == 1, stat)
        rows.append(("full recompute fp32 (stacked)", "torch", B, t_ref, c_ref, t_ref, c_ref, True, peak_rss_mb(), "",
                     ""))
        if args.module_reference:
            t, c, res = timed(lambda: reference_sample(model, cond, n), reps, B == 1, stat)
            rows.append(("full recompute fp32 (modules)", "torch", B, t, c, t_ref, c_ref, bool(torch.equal(res, ref)),
                         peak_rss_mb(), "", ""))
        modes = [(f"KV cache {p}", {"precision": p}, f"{weight_mb_per_step(model, p):.0f}") for p in PRECISIONS]
        if args.per_part:   # the layout before the stacked one, same run
            modes[:0] = [(f"KV {p} per-part plan", {"precision": p, "layout": per_part_layout},
                          f"{weight_mb_per_step(model, p):.0f}") for p in ("fp32", "bf16")]
        lengths = [int(k) for k in args.draft_tokens.split(",") if k]
        modes += [(f"KV fp32, {d} draft" + (f" k={k}" if lengths != [16] else ""), {"draft": d, "draft_tokens": k},
                   f"{weight_mb_per_step(model, d):.0f}+fp32/pass")
                  for d in args.drafts.split(",") if d and B == 1 for k in lengths]   # a B = 1 mode (parco.sampling)
        seen = set()
        for name, kw, mb in modes:
            layout = kw.pop("layout", nullcontext)
            for backend in backends if layout is nullcontext else ["torch"]:
                with layout():   # the ops that run (native falls back to torch where it cannot)
                    ran = decode_plan(model, kw.get("draft") or kw.get("precision", "fp32"), backend).step_backend(B)
                if (name, ran) in seen:
                    continue
                seen.add((name, ran))

                def run(kw=kw, layout=layout, backend=backend):
                    with layout(), draft_stats() as st:
                        return sample(model, cond, greedy=True, max_tokens=n, min_tokens=n, backend=backend, **kw), st

                t, c, (res, st) = timed(run, args.repeats, stat=stat)
                acc = f"{st['accepted'] / st['rounds']:.1f} ({st['rounds']})" if st["rounds"] else ""
                rows.append((name, ran, B, t, c, t_ref, c_ref, bool(torch.equal(res.tokens, ref)), peak_rss_mb(), mb,
                             acc))
    print()
    print(f"{'sampler':<30}{'backend':>8}{'B':>4}{'s/batch':>10}{'s/motion':>10}{'speed-up':>10}{'CPU s/mot':>11}"
          f"{'CPU spd-up':>11}{'tokens/s':>10}{'tokens==ref':>13}{'peak RSS MB':>13}{'weights MB/step':>17}"
          f"{'accepted/round':>16}")
    for name, ran, B, t, c, t_ref, c_ref, same, rss, mb, acc in rows:
        print(f"{name:<30}{ran:>8}{B:>4}{t:>10.3f}{t / B:>10.4f}{t_ref / t:>9.2f}x{c / B:>11.4f}{c_ref / c:>10.2f}x"
              f"{B * n * cfg.n_parts / t:>10.0f}{str(same):>13}{rss:>13.0f}{mb:>17}{acc:>16}")
    print(f"\ntimes: {args.stat} of {args.repeats} runs (the references at B > 1: one run, no warm-up); "
          f"speed-ups divide the time of 'full recompute fp32 (stacked)' (torch, same run, same B); "
          f"peak RSS is the process maximum so far (it holds the fp32 weights and every plan's copies: "
          f"torch stacked fp32 / bf16, torch per-part int8, native packed fp32 / bf16 / int8, each ~4 / 2 / 1 bytes "
          f"per weight, "
          f"{counts['trainable'] / 1e6:.0f} M weights); "
          f"tokens/s counts part tokens ({cfg.n_parts} per step); accepted/round: draft tokens accepted per fp32 "
          f"verify pass (of the last timed run; verify passes in brackets); load average at the end "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
