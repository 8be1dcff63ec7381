"""Part control of checkpoints side by side: held-out part accuracy and left-right exchange per seed.

For every checkpoint x guidance scale x seed, the same held-out prompts (``--prompts`` of the test
split's held-out clips, drawn with the seed, as ``parco eval --part-accuracy --seed S``) and the same
left-right pairs (``--left-right`` from the test and val captions, as ``parco eval --left-right``)
are generated and judged by the part classifier. One row per (checkpoint, guidance): the per-seed
values and their mean, the per-part accuracies, and the part accuracy by the prompt's number of
temporal phases (``parco.text.phase_texts``: "X, then Y" has two) with the extra actions per prompt.
Seeds and prompts are the same in every row, so rows compare side by side (model selection here
uses this, not the val loss: docs/results.md, "Session 7"). A sampling flag left out takes each
checkpoint's recommended value (``model_zoo.Sampling.resolve``: what ``parco run`` samples with, as in
``parco eval`` and ``benchmarks/fid_breakdown.py``); the official sampler is ``--guidance 1 --stop any
--top-k 0 --side-contrast 0 --mirror-arms 0``. Each row names the values it ran with.

    python benchmarks/part_control.py --dataset /tmp/emb/corpus [--checkpoint A B ...] \\
        [--guidance 2.5,4] [--stop any,mean] [--top-k 0,10] [--side-contrast 0,1] [--seeds 0,1,2] [--prompts 400] \\
        [--left-right 100] [-o rows.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",") if x]


def _ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x]


def by_phase(rows: list[dict]) -> dict[int, dict]:
    """Per-prompt rows of ``part_accuracy(per_prompt=True)`` -> {phases (3 = 3 or more): accuracy, extras, n}."""
    from parco.text import phase_texts

    out: dict[int, dict] = {}
    for k in (1, 2, 3):
        sel = [r for r in rows if min(max(len(phase_texts(r["text"])), 1), 3) == k]
        if sel:
            out[k] = {"n": len(sel), "part_accuracy": float(np.mean([np.mean(list(r["parts"].values())) for r in sel])),
                      "extra_per_prompt": float(np.mean([r["extra"] for r in sel]))}
    return out


def measure(ckpt: str, samplings: list, seeds: list[int], dataset: str, n_prompts: int, n_lr: int, classifier: str,
            log) -> list[dict]:
    """One row per ``model_zoo.Sampling`` of ``samplings`` (their None fields: the checkpoint's recommended values,
    as ``parco run`` and ``parco eval`` resolve them; the row records the resolved values)."""
    import torch

    from parco.eval import part_control as PC
    from parco.eval.part_classifier import PartClassifier
    from parco.eval.sources import CheckpointGenerator, load_bundle

    torch.set_num_threads(1)
    clf = PartClassifier.load(classifier)
    bundle = load_bundle(ckpt)
    test = PC.load_labelled_clips(dataset, "test")
    held = [c for c in test if c.heldout] or test
    pool = PC.left_right_pool(dataset, test)
    encoder, rows = None, []
    for how in samplings:
        gen = CheckpointGenerator(bundle, encoder=encoder, sampling=how, official=False)
        encoder = gen.encoder
        g, stop, k, m = gen.sampling.guidance, gen.sampling.stop, gen.sampling.top_k, gen.sampling.contrast
        row = {"checkpoint": ckpt, "guidance": g, "stop": stop, "top_k": k, "contrast": m,
               "mirror": gen.sampling.mirror, "draw": gen.sampling.draw, "draw_tokens": gen.sampling.draw_tokens,
               "seeds": seeds,
               "part_accuracy": [], "left_right": [], "left_right_swapped": [], "left_right_side": [], "per_part": [],
               "per_prompt": []}
        for seed in seeds:
            t0 = time.time()
            pa = PC.part_accuracy(clf, held, gen.generate, seed=seed, max_prompts=n_prompts, per_prompt=True)
            row["part_accuracy"].append(pa["part_accuracy"])
            row["per_part"].append(pa["per_part"])
            row["per_prompt"] += pa["per_prompt"]
            if n_lr:
                lr = PC.left_right_exchange(clf, pool, gen.generate, n_prompts=n_lr, seed=seed)
                row["left_right"].append(lr["success"])
                row["left_right_swapped"].append(lr["success_swapped_only"])
                row["left_right_side"].append(lr["success_side_only"])
            log(f"{ckpt} guidance {g} stop {stop} top-k {k} side contrast {m:g} mirror arms {row['mirror']:g} "
                f"draw guidance {row['draw']:g} draw tokens {row['draw_tokens']} seed {seed}: "
                f"part accuracy {pa['part_accuracy']:.3f}"
                + (f", left-right {row['left_right'][-1]:.2f}" if n_lr else "") + f" ({time.time() - t0:.0f} s)")
        row["phases"] = by_phase(row.pop("per_prompt"))
        row["per_part"] = {p: float(np.mean([d[p] for d in row["per_part"]])) for p in row["per_part"][0]}
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    def cell(xs, fmt):
        return (" / ".join(fmt.format(x) for x in xs) + " = " + fmt.format(np.mean(xs))) if xs else "-"

    lines = ["| checkpoint | guidance | stop | top-k | side contrast | mirror arms | draw guidance (tokens) "
             "| held-out part accuracy (per seed = mean) "
             "| left-right strict "
             "| swapped only | side only | Root / R_Leg / L_Leg / Backbone / R_Arm / L_Arm | 1- / 2- / 3-phase prompts (extra actions) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pp = " / ".join(f"{v:.2f}" for v in r["per_part"].values())
        ph = " / ".join(f"{d['part_accuracy']:.3f} ({d['extra_per_prompt']:.2f})" for d in r["phases"].values())
        draw = "-" if r.get("draw") in (None, r["guidance"]) else format(r["draw"], "g") + (
            "" if r.get("draw_tokens") is None else f" ({r['draw_tokens']})")
        lines.append(f"| {r['checkpoint']} | {r['guidance']:g} | {r['stop']} | {r.get('top_k') or '-'} | "
                     f"{r.get('contrast') or '-'} | {r.get('mirror') or '-'} | "
                     f"{draw} | "
                     f"{cell(r['part_accuracy'], '{:.3f}')} | "
                     f"{cell(r['left_right'], '{:.2f}')} | {cell(r['left_right_swapped'], '{:.2f}')} | "
                     f"{cell(r['left_right_side'], '{:.2f}')} | {pp} | {ph} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from parco.eval.assets import DEFAULT_CLASSIFIER
    from parco.model_zoo import PromptError, Sampling

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", nargs="+", default=["parco/assets/default"])
    ap.add_argument("--dataset", required=True, help="a corpus folder with labels and a held-out list")
    rec = "(default: each checkpoint's recommended value, what parco run samples with)"
    ap.add_argument("--guidance", type=_floats, default=[None], help=f"comma-separated scales, 1 = off {rec}")
    ap.add_argument("--stop", type=lambda v: v.split(","), default=[None],
                    help=f"comma-separated stop rules, any (official) and/or mean {rec}")
    ap.add_argument("--top-k", type=_ints, default=[None],
                    help=f"comma-separated top-k values, 0 = sample from every code {rec}")
    ap.add_argument("--side-contrast", type=_floats, default=[None],
                    help=f"comma-separated side-contrast scales, 0 = off {rec}")
    ap.add_argument("--mirror-arms", type=_floats, default=[None],
                    help=f"comma-separated mirror-coupling scales of the arms (parco.mirror), 0 = off {rec}")
    ap.add_argument("--draw-tokens", type=_ints, default=[None],
                    help=f"comma-separated token counts the draw guidance weighs, 50 = every token {rec}")
    ap.add_argument("--draw-guidance", type=_floats, default=[None],
                    help=f"comma-separated draw-guidance scales (parco.sampling, 'Draw guidance') {rec}")
    ap.add_argument("--seeds", type=_ints, default=[0, 1, 2], help="comma-separated seeds (default 0,1,2)")
    ap.add_argument("--prompts", type=int, default=400, help="held-out prompts per seed (default 400)")
    ap.add_argument("--left-right", type=int, default=100, help="left-right pairs per seed (0 = skip; default 100)")
    ap.add_argument("--classifier", default=str(DEFAULT_CLASSIFIER))
    ap.add_argument("-o", "--output", type=Path, default=None, help="write the rows as JSON")
    args = ap.parse_args(argv)
    try:     # every combination of the lists, each value checked by Sampling (one line naming the flag)
        samplings = [Sampling(guidance=g, stop=stop, top_k=k, contrast=m, mirror=a, draw=w, draw_tokens=n)
                     for g in args.guidance for stop in args.stop for k in args.top_k for m in args.side_contrast
                     for a in args.mirror_arms for w in args.draw_guidance for n in args.draw_tokens]
    except PromptError as exc:
        print(f"part_control: {exc}", file=sys.stderr)
        return 2
    if not (Path(args.dataset) / "test.txt").is_file():
        print(f"part_control: --dataset {args.dataset} has no test.txt; expected a corpus folder "
              "(parco corpus build DIR)", file=sys.stderr)
        return 2
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    rows = [r for ck in args.checkpoint
            for r in measure(ck, samplings, args.seeds, args.dataset, args.prompts, args.left_right,
                             args.classifier, log)]
    print(table(rows))
    if args.output:
        args.output.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
