"""``parco train vq | tokenize | t2m``: the three training stages; ``parco train mirror``: a checkpoint's mirror
table (``parco.mirror``), counted from the data after stage 1.

Defaults are the official recipe (reference §3.5, §4.5); ``--preset tiny``/``small``
and fewer ``--iters`` make CPU runs feasible. Multi-GPU: run the same command under
``torchrun --nproc_per_node N -m parco.cli train ...`` (DDP; gloo on CPU).
``--resume`` continues a run from ``OUT/state.pt`` and ``OUT/last/``.
See docs/training.md for the exact commands of the embedded default model.
"""
from __future__ import annotations

import argparse
import dataclasses

from parco.errors import ParcoError
from parco.text import MAX_PHASES


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (use 1 on a shared CPU: OpenMP spinning makes 2+ threads far slower)")
    p.add_argument("--no-amp", dest="amp", action="store_false", help="disable bf16 autocast on CUDA")
    p.add_argument("--cpu-amp", action="store_true",
                   help="bf16 autocast on CPU too: about 2x faster a step on CPUs with native bf16 (AVX512-BF16, "
                        "AMX), slower on others (benchmarks/train_step.py compares both on this machine)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a model-config field of the preset (repeatable), e.g. --set width=32")
    p.add_argument("--resume", action="store_true", help="continue from OUT/state.pt and OUT/last/")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="stage", required=True)

    vq = sub.add_parser("vq", help="train the part VQ-VAEs")
    vq.add_argument("--data", required=True, help="dataset folder (HumanML3D layout)")
    vq.add_argument("--out", required=True, help="run directory")
    vq.add_argument("--preset", default="paper", choices=("paper", "small", "tiny"))
    vq.add_argument("--partition", default="six", choices=("six", "uplow"))
    vq.add_argument("--batch", type=int, default=256)
    vq.add_argument("--window", type=int, default=64)
    vq.add_argument("--lr", type=float, default=2e-4)
    vq.add_argument("--warmup", type=int, default=999)
    vq.add_argument("--iters", type=int, default=300_000, help="steps after warm-up")
    vq.add_argument("--milestones", type=_ints, default=(200_000,), help="comma-separated steps after warm-up")
    vq.add_argument("--gamma", type=float, default=0.05)
    vq.add_argument("--val-every", type=int, default=1000)
    vq.add_argument("--log-every", type=int, default=50)
    vq.add_argument("--limit", type=int, default=None, help="use at most N clips per split")
    vq.add_argument("--init", default=None, help="start from this checkpoint's VQ-VAE weights and codebooks "
                                                 "(fine-tuning on more data: same model config and Mean/Std, "
                                                 "fresh optimiser)")
    vq.add_argument("--freeze-encoder", action="store_true",
                    help="with --init: train the decoders only; the encoders and codebooks stay fixed, so every "
                         "clip keeps its code ids and a transformer trained on them stays valid")
    _common(vq)

    tok = sub.add_parser("tokenize", help="encode the dataset with a trained VQ-VAE")
    tok.add_argument("--data", required=True)
    tok.add_argument("--vq", required=True, help="VQ checkpoint directory (e.g. RUN/last)")
    tok.add_argument("--out", required=True, help="directory for tokens_<split>.npz")
    tok.add_argument("--splits", type=lambda s: tuple(s.split(",")), default=("train", "val"))
    tok.add_argument("--min-frames", type=int, default=None)
    tok.add_argument("--max-frames", type=int, default=200)
    tok.add_argument("--limit", type=int, default=None)
    tok.add_argument("--seed", type=int, default=123)
    tok.add_argument("--threads", type=int, default=None, help="torch CPU threads (use 1 on a shared CPU)")
    tok.add_argument("--no-progress", dest="progress", action="store_false")

    mir = sub.add_parser("mirror", help="count the mirror table of a checkpoint's arm codebooks (parco.mirror)")
    mir.add_argument("--data", required=True, help="dataset folder with mirrored clips (NAME and MNAME)")
    mir.add_argument("--checkpoint", required=True, help="checkpoint directory with the VQ-VAE (e.g. RUN/best)")
    mir.add_argument("--out", default=None, help="write the checkpoint with its table here (default: in place)")
    mir.add_argument("--split", default="train")
    mir.add_argument("--threads", type=int, default=None, help="torch CPU threads (use 1 on a shared CPU)")
    mir.add_argument("--no-progress", dest="progress", action="store_false")

    t2m = sub.add_parser("t2m", help="train the part-coordinated transformer")
    t2m.add_argument("--data", required=True)
    t2m.add_argument("--vq", required=True, help="VQ checkpoint directory")
    t2m.add_argument("--tokens", required=True, help="directory written by `parco train tokenize`")
    t2m.add_argument("--out", required=True)
    t2m.add_argument("--preset", default="paper", choices=("paper", "small", "tiny"))
    t2m.add_argument("--text-encoder", default="minilm", choices=("minilm", "clip"))
    t2m.add_argument("--side", default="slots", type=lambda v: {"none": False, "keywords": True}.get(v, v),
                     choices=(False, True, "slots"), metavar="{none,keywords,slots}",
                     help="left/right conditioning: none, 6 keyword values, or keyword values + side slots")
    t2m.add_argument("--phases", type=int, default=0, metavar="K", choices=range(MAX_PHASES + 1),
                     help="K phase slots: the prompt's first K temporal phases (split at 'then', 'after that', "
                          "...) embedded separately (parco.text); 0 = off")
    t2m.add_argument("--bilateral", action="store_true",
                     help="side slots also take clauses naming both arms or both legs ('raises both arms', "
                          "'claps'), in both slots of the pair (parco.text; needs --side slots)")
    t2m.add_argument("--text-cache", default=None, help="caption-condition cache file (default OUT/text_features.pt)")
    t2m.add_argument("--clip-dir", default=None, help="local HF CLIP ViT-B/32 directory (for --text-encoder clip)")
    t2m.add_argument("--no-fuse", dest="fuse", action="store_false", help="coordination off (ablation)")
    t2m.add_argument("--init", default=None, help="start from this checkpoint's transformer weights "
                                                  "(fine-tuning: same model config, fresh optimiser; a checkpoint "
                                                  "without phase slots is widened to --phases K, new inputs "
                                                  "weighted 0; one with fewer layers is deepened to "
                                                  "--set n_layers=N, new layers starting as the identity)")
    t2m.add_argument("--cond-drop", type=float, default=0.0,
                     help="probability of training a sample on the null (all-zero) condition, for "
                          "classifier-free guidance at sampling time (official: 0)")
    t2m.add_argument("--sample-weight", default="uniform", choices=("uniform", "tokens"),
                     help="how batch items are drawn: uniform over items (official: one per time-ranged caption "
                          "and one per clip), or in proportion to each item's code count, so long multi-phase "
                          "clips are drawn as often as their share of the motion")
    t2m.add_argument("--batch", type=int, default=128)
    t2m.add_argument("--lr", type=float, default=1e-4)
    t2m.add_argument("--iters", type=int, default=300_000)
    t2m.add_argument("--milestones", type=_ints, default=(150_000,))
    t2m.add_argument("--gamma", type=float, default=0.05)
    t2m.add_argument("--pkeep", type=float, default=0.4)
    t2m.add_argument("--self-feed", type=float, default=0.0,
                     help="scheduled sampling (not in the paper): probability that an input code is replaced by "
                          "the model's own draw for that position (one extra no-grad pass per step; the Mask "
                          "corruption of --pkeep is applied after it; official: 0)")
    t2m.add_argument("--self-feed-top-k", type=int, default=5, help="--self-feed draws among the model's top-k "
                                                                    "codes (0: all codes)")
    t2m.add_argument("--drop-p", type=float, default=1 / 3)
    t2m.add_argument("--val-every", type=int, default=10_000)
    t2m.add_argument("--log-every", type=int, default=100)
    t2m.add_argument("--val-samples", type=int, default=256)
    t2m.add_argument("--select", default="val_loss", choices=("val_loss", "val_greedy_err"))
    _common(t2m)
    return parser


def _fields(cls, args: argparse.Namespace) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in names}


def main(args: argparse.Namespace) -> int:
    for name in ("batch", "iters"):
        if getattr(args, name, 1) < 1:
            raise ParcoError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not 0.0 <= getattr(args, "cond_drop", 0.0) < 1.0:
        raise ParcoError(f"--cond-drop must be in [0, 1), got {args.cond_drop}; 0.1 is usual for guidance")
    if not 0.0 <= getattr(args, "self_feed", 0.0) <= 1.0 or getattr(args, "self_feed_top_k", 0) < 0:
        raise ParcoError(f"--self-feed must be in [0, 1] and --self-feed-top-k >= 0, got {args.self_feed} and "
                         f"{args.self_feed_top_k}; 0.3 with top-k 5 is a start")
    if args.stage == "vq":
        from parco.train.vq import VQTrainConfig, train_vq

        out = train_vq(VQTrainConfig(**_fields(VQTrainConfig, args)), resume=args.resume)
        print(f"VQ run written to {out} (checkpoints {out}/best, {out}/last; metrics {out}/val.csv)")
    elif args.stage == "mirror":
        import torch

        from parco.mirror import build_table

        if args.threads:
            torch.set_num_threads(int(args.threads))
        info = build_table(args.data, args.checkpoint, args.out, args.split, args.progress)
        print(f"mirror table of {info['pairs']} clip pairs ({info['steps']} steps; the most frequent left code of a "
              f"right code agrees on {info['agreement']:.0%} of them) written to {args.out or args.checkpoint}")
    elif args.stage == "tokenize":
        from parco.train.tokenize import TokenizeConfig, tokenize

        for path in tokenize(TokenizeConfig(**_fields(TokenizeConfig, args))):
            print(f"wrote {path}")
    else:
        from parco.train.t2m import T2MTrainConfig, train_t2m

        out = train_t2m(T2MTrainConfig(**_fields(T2MTrainConfig, args)), resume=args.resume)
        print(f"t2m run written to {out} (checkpoints {out}/best, {out}/last; metrics {out}/val.csv)")
    return 0
