"""``parco generate "TEXT" -o motion.npz``: text -> HumanMotion with a ParCo checkpoint.

Options: ``--seed N`` (categorical sampling is reproducible per seed), ``--length S``
(seconds, 1-10; the End token is suppressed until then and the sample stops there),
``--checkpoint DIR`` (default: the embedded model), ``--text-feature FEAT.npy`` (a
precomputed condition vector used instead of the text encoder), ``--greedy``, ``--top-k K``,
``--temperature T``, ``--stop any|mean`` (the sampler's stop rule, ``parco.sampling.sample``),
``--guidance S`` (classifier-free guidance scale, 1 = off), ``--side-contrast M`` (0 = off; not with
``--text-feature``, which has no prompt to mirror); ``--top-k``, ``--stop``, ``--guidance`` and ``--side-contrast``
default to the checkpoint's recommended ones (``model_zoo.Sampling``; the official sampler's where it names none),
``--candidates N`` (N samples in one batch, the best text match of the shipped corpus evaluator
is kept; clips under 1 s last), ``--save-tokens TOKENS.npz`` (the sampled ids per part, official
part order, schema ``ParcoSampleTokens/1``: one (L,) int64 array per part name, ``parts``, ``length``).

Prompts: empty or whitespace-only text and non-UTF-8 bytes are refused with a one-line
error; prompts over 1000 characters are cut at a word boundary with a warning; other
languages are accepted (meaningful results need English). A timing split (interpreter
start-up, model load, text encoding, sampling, decoding) goes to stderr.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from parco.errors import ParcoError

TOKENS_SCHEMA = "ParcoSampleTokens/1"


def _since_process_start() -> float | None:
    """Seconds since this process started (Linux /proc), or None."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def build_parser(prog: str) -> argparse.ArgumentParser:
    from parco.model_zoo import add_sampling_arguments

    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("text", help="motion description, e.g. \"a person waves with the right hand\"")
    p.add_argument("-o", "--out", required=True, help="output HumanMotion .npz")
    p.add_argument("--seed", type=int, default=None, help="sampling seed (default: random, printed)")
    p.add_argument("--length", type=float, default=None, metavar="S", help="duration in seconds (1-10)")
    p.add_argument("--checkpoint", default=None, metavar="DIR", help="checkpoint directory (default: embedded)")
    p.add_argument("--clip-dir", default=None, help="local CLIP ViT-B/32 directory for CLIP checkpoints")
    p.add_argument("--text-feature", default=None, metavar="FEAT.npy", help="precomputed condition (dim,)")
    add_sampling_arguments(p)
    p.add_argument("--candidates", type=int, default=1, metavar="N",
                   help="sample N motions in one batch and keep the one the shipped corpus evaluator matches best "
                        "with the text (clips under 1 s last; parco.pipeline.candidate_match). Default 1")
    p.add_argument("--save-tokens", default=None, metavar="TOKENS.npz", help="also save the sampled token ids")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: one motion gains nothing from more, and on a busy CPU "
                        "OpenMP spinning makes 2 threads several times slower)")
    p.add_argument("--quiet", action="store_true", help="no timing line")
    return p


def _load_feature(path: str):
    import numpy as np

    try:
        feat = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ParcoError(f"{path}: no such file; expected a .npy condition vector") from None
    except (ValueError, OSError) as exc:
        raise ParcoError(f"{path}: not a pickle-free .npy file ({exc})") from None
    if feat.dtype.kind not in "fiu" or feat.size == 0 or (feat.ndim == 2 and feat.shape[0] != 1) or feat.ndim > 2:
        raise ParcoError(f"{path}: condition must be a numeric (dim,) or (1, dim) array, got {feat.dtype} "
                         f"{feat.shape}")
    return feat.reshape(-1)


def _best_candidate(model, text: str, args, how):
    """``args.candidates`` samples in one batch; the best text match of the shipped corpus evaluator wins,
    clips shorter than ``parco.pipeline.MIN_CANDIDATE_S`` last.  A ``Generation`` with ``candidate``/``match``."""
    from parco.model_zoo import Generation, fresh_seed
    from parco.pipeline import MIN_CANDIDATE_S, candidate_match, pick_candidate

    t0 = time.perf_counter()
    seed = args.seed if args.seed is not None else fresh_seed()
    pool = model.generate_batch(text, args.candidates, seed=seed, length_s=args.length, sampling=how)
    t1 = time.perf_counter()
    match = candidate_match(text, pool, args.checkpoint)
    if match is None:
        raise ParcoError("--candidates: the corpus evaluator cannot rank these samples (their features do not fit it; "
                         "use --candidates 1)")
    i = pick_candidate([float(m.duration_s < MIN_CANDIDATE_S) for m in pool], match)
    timings = {"sample_decode_s": t1 - t0, "rank_s": time.perf_counter() - t1}
    return Generation(pool[i], {}, seed, timings, candidate=i, match=match, sampling=model.sampling(how))


def main(args: argparse.Namespace) -> int:
    from parco.model_zoo import Sampling, clean_prompt, length_tokens

    started = _since_process_start()
    t0 = time.perf_counter()
    cond = None
    if args.text_feature:
        cond = _load_feature(args.text_feature)
        text = " ".join(str(args.text).split())
    else:
        text, warning = clean_prompt(args.text)
        if warning:
            print(f"parco generate: warning: {warning}", file=sys.stderr)
    length_tokens(args.length, 20.0, 4, 50)  # range check before the (slower) model load
    how = Sampling.from_args(args)
    if args.candidates < 1:
        raise ParcoError(f"--candidates must be >= 1 (1 = a single sample), got {args.candidates}")
    if args.candidates > 1 and (args.greedy or args.text_feature or args.save_tokens):
        raise ParcoError("--candidates N > 1 ranks categorical samples of a text; it cannot be combined with "
                         "--greedy, --text-feature or --save-tokens (use --candidates 1)")
    if args.candidates > 1 and args.checkpoint:
        raise ParcoError(f"--candidates ranks with the corpus evaluator, which knows only the embedded model's corpus; "
                         f"--checkpoint {args.checkpoint} is another model (use --candidates 1)")

    import torch

    if args.threads < 1:
        raise ParcoError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    from parco.model_zoo import load_checkpoint, load_default

    model = load_checkpoint(args.checkpoint, clip_dir=args.clip_dir) if args.checkpoint else load_default()
    if cond is None:
        model.encoder.encode(["warm up"])  # load the text model now so "load" and "encode" split cleanly
    t_load = time.perf_counter() - t0
    if args.candidates > 1:
        gen = _best_candidate(model, text, args, how)
    else:
        gen = model.generate_full(text, seed=args.seed, length_s=args.length, cond=cond, sampling=how)
    gen.motion.save(args.out)
    if args.save_tokens:
        import numpy as np

        from parco.contract import save_npz

        arrays = {name: np.asarray(ids, np.int64) for name, ids in gen.tokens.items()}
        save_npz(args.save_tokens, TOKENS_SCHEMA, arrays | {"parts": np.array(list(gen.tokens)),
                                                           "length": len(next(iter(gen.tokens.values())))})
    m = gen.motion
    label = gen.sampling.label()
    seed = ("greedy" if gen.seed is None else f"seed {gen.seed}") + (f", {label}" if label else "")
    pick = (f", candidate {gen.candidate} of {args.candidates}, text match "
            + " / ".join(f"{x:.3f}" for x in gen.match)) if gen.candidate is not None else ""
    print(f"wrote {args.out}: {m.n_frames} frames, {m.duration_s:.1f} s at {m.fps:g} fps ({seed}{pick})")
    if not args.quiet:
        t = gen.timings
        total = (started or 0.0) + (time.perf_counter() - t0)
        startup = f"start-up {started:.2f} s, " if started is not None else ""
        steps = (f"encode + sample + decode {t['sample_decode_s']:.2f} s ({args.candidates} candidates), "
                 f"rank {t['rank_s']:.2f} s" if gen.candidate is not None else
                 f"encode {t['encode_text_s']:.2f} s, sample {t['sample_s']:.2f} s, decode {t['decode_s']:.2f} s")
        print(f"timing: {startup}load {t_load:.2f} s, {steps}, total {total:.2f} s", file=sys.stderr)
    return 0
