"""Draft decoding on the trained embedded model: exact greedy tokens and draft acceptance.

For N corpus-style prompts (``parco.corpus`` captions drawn with a fixed seed, distinct), greedy
B = 1 sampling of ``parco.load_default()`` (small preset, the model stops on its own) in plain
fp32, then with each draft of ``--drafts`` (``sample(..., draft=X, draft_tokens=k)``: X proposes,
one fp32 pass verifies) and in the plain reduced precisions. Prints per mode how many prompts give
exactly the fp32 greedy tokens and lengths, and for the drafts the mean number of draft tokens
accepted per verify round and the share of proposed tokens accepted (``parco.sampling.draft_stats``;
a round also ends at End, so short motions cap the first) beside the same on a randomly
initialised model of the same preset (End masked, 50 tokens, as in ``benchmarks/sampler.py``).

    python benchmarks/draft_trained.py [--prompts 300] [--drafts int8,bf16] [--draft-tokens 16]
                                       [--threads 2] [--random-prompts 20]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from parco import native  # noqa: E402
from parco.corpus import text  # noqa: E402
from parco.corpus.spec import sample_clip  # noqa: E402
from parco.model_zoo import load_default  # noqa: E402
from parco.sampling import draft_stats, resolve_backend, sample  # noqa: E402
from parco.transformer import ParCoTransformer  # noqa: E402

PROMPT_SEED = 11


def prompts(n: int) -> list[str]:
    """``n`` distinct whole-clip captions of corpus clip specs drawn with ``PROMPT_SEED``."""
    out: list[str] = []
    i = 0
    while len(out) < n:
        spec = sample_clip(np.random.default_rng([PROMPT_SEED, i]))
        i += 1
        caption = text.captions(spec, [(0.0, 1.0)] * len(spec.segments))[0][0]
        if caption not in out:
            out.append(caption)
    return out


def run(model: ParCoTransformer, conds: torch.Tensor, drafts: list[str], k: int, fixed: int | None) -> dict:
    """Per mode: prompts with the fp32 tokens, accepted tokens, rounds, seconds."""
    length = {} if fixed is None else {"max_tokens": fixed, "min_tokens": fixed}
    modes = [(f"{d} draft k={k}", {"draft": d, "draft_tokens": k}) for d in drafts]
    modes += [(f"plain {d}", {"precision": d}) for d in drafts]
    res = {name: {"same": 0, "accepted": 0, "rounds": 0, "proposed": 0, "s": 0.0} for name, _ in modes}
    res["fp32"] = {"same": len(conds), "tokens": 0, "s": 0.0}
    for b in range(len(conds)):
        c = conds[b:b + 1]
        t = time.perf_counter()
        ref = sample(model, c, **length)
        res["fp32"]["s"] += time.perf_counter() - t
        res["fp32"]["tokens"] += int(ref.lengths[0])
        for name, kw in modes:
            with draft_stats() as st:
                t = time.perf_counter()
                got = sample(model, c, **length, **kw)
                res[name]["s"] += time.perf_counter() - t
            r = res[name]
            r["same"] += bool(torch.equal(got.tokens, ref.tokens) and torch.equal(got.lengths, ref.lengths))
            r["accepted"] += st["accepted"]
            r["rounds"] += st["rounds"]
            r["proposed"] += st["proposed"]
    return res


def report(title: str, res: dict, n: int) -> None:
    print(f"\n{title}: {n} prompts, {res['fp32']['tokens'] / n:.1f} tokens per prompt on average (fp32 greedy)")
    print(f"{'mode':<20}{'== fp32 greedy':>16}{'accepted/round':>16}{'accepted/proposed':>19}{'rounds/prompt':>15}"
          f"{'s/prompt':>10}")
    for name, r in res.items():
        acc = f"{r['accepted'] / r['rounds']:.2f}" if r.get("rounds") else ""
        rate = f"{r['accepted'] / r['proposed']:.3f}" if r.get("proposed") else ""
        rounds = f"{r['rounds'] / n:.2f}" if "rounds" in r and "draft" in name else ""
        print(f"{name:<20}{r['same']:>10}/{n:<5}{acc:>16}{rate:>19}{rounds:>15}{r['s'] / n:>10.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prompts", type=int, default=300)
    ap.add_argument("--drafts", default="int8,bf16")
    ap.add_argument("--draft-tokens", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--random-prompts", type=int, default=20,
                    help="conditions for the randomly initialised model of the same preset (0: skip)")
    args = ap.parse_args()
    if args.prompts < 1 or args.draft_tokens < 1:
        raise SystemExit(f"--prompts and --draft-tokens must be >= 1, got {args.prompts}, {args.draft_tokens}")
    torch.set_num_threads(args.threads)
    drafts = [d for d in args.drafts.split(",") if d]
    loaded = load_default()
    model = loaded.transformer
    caps = prompts(args.prompts)
    conds = torch.cat([loaded.condition(c) for c in caps]).float()
    print(f"trained embedded model ({model.cfg.d_model}-d, {model.cfg.n_layers} layers), torch {torch.__version__}, "
          f"threads {args.threads}, load average {os.getloadavg()[0]:.2f}")
    print(f"native kernels: {native.status()}; backends: "
          + ", ".join(f"{p} {resolve_backend(model, p)}" for p in ["fp32", *drafts]))
    report("trained embedded model (stops on its own)", run(model, conds, drafts, args.draft_tokens, None), len(caps))
    if args.random_prompts:
        torch.manual_seed(0)
        rand = ParCoTransformer(model.cfg).eval()
        rc = torch.randn(args.random_prompts, model.cfg.cond_dim, generator=torch.Generator().manual_seed(1))
        report("random weights, same preset (End masked, 50 tokens)",
               run(rand, rc, drafts, args.draft_tokens, model.cfg.max_tokens), args.random_prompts)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
