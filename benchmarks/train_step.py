"""Training-step benchmark on CPU: float32 against bf16 autocast (``parco train ... --cpu-amp``).

For each stage (``t2m``: the part-coordinated transformer; ``vq``: the six part VQ-VAEs) the script
builds the model from one seed, makes two copies with the same weights and optimiser (AdamW, the
trainers' settings), and runs the same random batches through both, the two precisions taking turns
step by step, so machine load falls on both alike. It prints per precision the median seconds per
step (after ``--warmup`` steps each), the speed-up of bf16 over float32, the loss of the last step in
each precision and their relative difference (bf16 rounds activations, so the two drift apart a
little; a large difference would mean the bf16 path trains something else), and whether this CPU
has native bf16 (``parco.train.loop.cpu_bf16_native``: AVX512-BF16 or AMX; without it bf16 is
emulated and slower, and the trainers warn).

The batches are random code ids / random features of the real shapes (batch 64, 50 tokens per
part, the embedded model's MiniLM condition with side and three phase slots; VQ windows of 64 frames
of the 263-d HumanML3D features), because a step's cost depends on shapes, not values. The exit status is non-zero when a precision's losses are not finite, or when
``--expect-speedup X`` is given and bf16 is less than X times faster.

    python benchmarks/train_step.py [--stage t2m,vq] [--steps 8] [--warmup 2] [--threads 1]
                                    [--d-model 96] [--layers 3] [--heads 4] [--batch 64]
                                    [--expect-speedup 1.3]
"""
from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from parco.config import TransformerConfig, VQConfig  # noqa: E402
from parco.train import loop  # noqa: E402
from parco.train.t2m_data import Vocab, make_batch, t2m_loss  # noqa: E402
from parco.vqvae import ParCoVQVAE  # noqa: E402

PRECISIONS = ("float32", "bf16")


def _t2m_case(args: argparse.Namespace):
    from parco.text import MiniLMEncoder, side_dim
    from parco.transformer import ParCoTransformer

    cond_dim = side_dim("slots", MiniLMEncoder.base_dim, phases=3)  # the embedded model's condition
    cfg = TransformerConfig.preset("small", d_model=args.d_model, n_layers=args.layers, n_heads=args.heads,
                                   codebook_size=512, cond_dim=cond_dim)
    torch.manual_seed(args.seed)
    model = ParCoTransformer(cfg)
    vocab = Vocab(cfg.codebook_size)
    rng = np.random.default_rng(args.seed)

    def batch():
        codes = [rng.integers(0, cfg.codebook_size, (cfg.n_parts, 50)) for _ in range(args.batch)]
        inp, tgt = make_batch(codes, rng, vocab, block_size=cfg.block_size, pkeep=0.6)
        return inp, torch.from_numpy(rng.standard_normal((args.batch, cfg.cond_dim)).astype(np.float32)), tgt

    def loss(net, b, bf16: bool):
        inp, cond, tgt = b
        with loop.autocast(torch.device("cpu"), True, cpu=bf16):
            logits = net(inp, cond)
        return t2m_loss(logits, tgt, vocab.pad)[0]

    return model, batch, loss


def _vq_case(args: argparse.Namespace):
    from parco.train.vq import to_parts

    cfg = VQConfig.preset("small")
    torch.manual_seed(args.seed)
    model = ParCoVQVAE(cfg, "humanml3d")
    rng = np.random.default_rng(args.seed)

    def batch():
        return to_parts(rng.standard_normal((args.batch, 64, 263)), "humanml3d", cfg.parts, "cpu")

    def loss(net, b, bf16: bool):
        with loop.autocast(torch.device("cpu"), True, cpu=bf16):
            _, losses = net(b)
        return losses.total

    return model, batch, loss


CASES = {"t2m": _t2m_case, "vq": _vq_case}


def run_stage(stage: str, args: argparse.Namespace) -> dict:
    model, make, loss_of = CASES[stage](args)
    nets, opts = {}, {}
    for prec in PRECISIONS:
        nets[prec] = copy.deepcopy(model).train()
        opts[prec] = torch.optim.AdamW(nets[prec].parameters(), lr=1e-4, betas=(0.5, 0.9), weight_decay=1e-6)
    times: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    last: dict[str, float] = {}
    for step in range(args.warmup + args.steps):
        b = make()
        for prec in PRECISIONS:
            torch.manual_seed(args.seed + step)  # the same dropout masks in both
            t0 = time.perf_counter()
            loss = loss_of(nets[prec], b, prec == "bf16")
            opts[prec].zero_grad(set_to_none=True)
            loss.backward()
            opts[prec].step()
            dt = time.perf_counter() - t0
            if step >= args.warmup:
                times[prec].append(dt)
            last[prec] = float(loss.detach())
    med = {p: statistics.median(times[p]) for p in PRECISIONS}
    n_params = sum(p.numel() for p in model.parameters())
    return {"stage": stage, "params": n_params, "median_s": med, "speedup": med["float32"] / med["bf16"],
            "loss": last, "loss_rel_diff": abs(last["bf16"] - last["float32"]) / max(abs(last["float32"]), 1e-12)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage", default="t2m,vq", help="comma-separated: t2m, vq")
    ap.add_argument("--steps", type=int, default=8, help="timed steps per precision")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps per precision first")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--d-model", type=int, default=96)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--expect-speedup", type=float, default=None,
                    help="exit non-zero when bf16 is less than this many times faster than float32")
    args = ap.parse_args(argv)
    stages = [s.strip() for s in args.stage.split(",") if s.strip()]
    bad = [s for s in stages if s not in CASES]
    if bad or not stages:
        ap.error(f"--stage {args.stage!r}: expected a comma-separated list of {', '.join(CASES)}")
    if args.steps < 1 or args.warmup < 0:
        ap.error("--steps must be >= 1 and --warmup >= 0")
    torch.set_num_threads(args.threads)
    native = loop.cpu_bf16_native()
    print(f"torch {torch.__version__}, {args.threads} thread(s), CPU capability {torch.backends.cpu.get_cpu_capability()}"
          f", native bf16: {'unknown' if native is None else native}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'stage':<6} {'params':>10} {'float32 s/step':>15} {'bf16 s/step':>12} {'speed-up':>9} "
          f"{'loss float32':>13} {'loss bf16':>10} {'rel. diff':>10}")
    ok = True
    for stage in stages:
        r = run_stage(stage, args)
        print(f"{r['stage']:<6} {r['params']:>10,} {r['median_s']['float32']:>15.3f} {r['median_s']['bf16']:>12.3f} "
              f"{r['speedup']:>8.2f}x {r['loss']['float32']:>13.4f} {r['loss']['bf16']:>10.4f} "
              f"{r['loss_rel_diff']:>10.1e}")
        if not all(np.isfinite(v) for v in r["loss"].values()):
            print(f"FAIL {stage}: a loss is not finite", file=sys.stderr)
            ok = False
        if args.expect_speedup is not None and r["speedup"] < args.expect_speedup:
            print(f"FAIL {stage}: bf16 speed-up {r['speedup']:.2f}x < expected {args.expect_speedup:.2f}x",
                  file=sys.stderr)
            ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
