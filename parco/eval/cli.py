"""``parco eval``: the T2M metrics table, part accuracy, left-right exchange, evaluator training.

Examples::

    parco eval --checkpoint default --dataset CORPUS --evaluator corpus -o results.json
    parco eval --checkpoint CKPT --dataset HumanML3D --evaluator t2m:checkpoints/t2m --glove glove
    parco eval --checkpoint default --dataset CORPUS --part-accuracy --left-right 100 --source none
    parco eval --dataset CORPUS --train-evaluator ev.safetensors --train-classifier clf.safetensors

``--evaluator``: ``corpus`` (the shipped corpus evaluator), ``corpus:PATH``, or
``t2m:DIR`` (the official T2M release: ``DIR/text_mot_match/model/finest.tar``, or
the ``.tar`` itself; needs ``--glove DIR`` and uses ``--eval-stats DIR`` with
``mean.npy``/``std.npy`` — the official ``VQVAEV3_CB1024_CMT_H1024_NRES3/meta`` —
or else the dataset's ``Mean.npy``/``Std.npy``).
``--source``: comma list of ``real``, ``vq``, ``model`` (default: all that the
checkpoint supports), or ``none``.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from parco.errors import ParcoError

from parco.eval.assets import DEFAULT_CLASSIFIER


def build_parser(prog: str) -> argparse.ArgumentParser:
    from parco.model_zoo import add_sampling_arguments

    p = argparse.ArgumentParser(prog=prog, description="Evaluate a checkpoint with the T2M protocol "
                                "(R-precision, FID, MM-Dist, Diversity, MModality) and part-control tests.")
    p.add_argument("--checkpoint", default="default", help="checkpoint directory or 'default' (embedded model)")
    p.add_argument("--dataset", required=True, help="dataset directory in the HumanML3D layout")
    p.add_argument("--dataset-kind", default="humanml3d", choices=["humanml3d", "kit"])
    p.add_argument("--split", default="test")
    p.add_argument("--evaluator", default="corpus", help="corpus | corpus:PATH | t2m:DIR")
    p.add_argument("--glove", help="GloVe directory (our_vab_*) for the t2m evaluator")
    p.add_argument("--eval-stats", help="directory with mean.npy/std.npy used by the t2m evaluator")
    p.add_argument("--source", default="auto", help="comma list of real, vq, model; or none (default: all)")
    p.add_argument("--replications", type=int, default=20)
    p.add_argument("--mm-replications", type=int, default=5)
    p.add_argument("--mm-generations", type=int, default=30)
    p.add_argument("--mm-texts", type=int, default=None, help="cap on texts used for MModality (default all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model-name", default="ParCo (embedded)", help="row label of the generated motions")
    p.add_argument("--part-accuracy", action="store_true", help="part accuracy on held-out prompts")
    p.add_argument("--left-right", type=int, default=0, metavar="N", help="left-right exchange on N prompts")
    p.add_argument("--classifier", default=str(DEFAULT_CLASSIFIER), help="part classifier (.safetensors)")
    g = p.add_argument_group("sampling of the generated motions (default: the official protocol, categorical, "
                             "temperature 1, no top-k, a sample stops when any part draws End)")
    add_sampling_arguments(g, official=True)
    g.add_argument("--rerank", type=int, default=1, metavar="N",
                   help="part control only: N candidates per prompt, the one the product pipeline keeps "
                        "(parco.pipeline.select_candidate with the corpus evaluator's text match)")
    p.add_argument("--train-evaluator", metavar="OUT", help="train a corpus evaluator on --dataset's train split")
    p.add_argument("--train-classifier", metavar="OUT", help="train a part classifier on --dataset's train split")
    p.add_argument("--steps", type=int, default=1500, help="training steps (evaluator / classifier)")
    p.add_argument("--max-seconds", type=float, default=None, help="training time cap per network")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice; 1 is "
                   "fastest for the small corpus networks on a busy 2-core machine)")
    p.add_argument("-o", "--output", help="write results as JSON")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def _log(args):
    return (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))


def load_evaluator(spec: str, args):
    kind, _, arg = spec.partition(":")
    if kind == "corpus":
        from parco.eval.corpus_evaluator import CorpusEvaluator, shipped_evaluator
        return CorpusEvaluator.load(arg) if arg else shipped_evaluator()
    if kind == "t2m":
        from parco.eval.t2m_evaluator import T2MEvaluator
        if not args.glove:
            raise ParcoError("--evaluator t2m needs --glove DIR (the T2M release's glove/ folder)")
        root = Path(arg)
        tar = root if root.suffix == ".tar" else root / "text_mot_match" / "model" / "finest.tar"
        stats = Path(args.eval_stats) if args.eval_stats else None
        if stats is not None:
            mean, std = np.load(stats / "mean.npy"), np.load(stats / "std.npy")
        else:
            mean, std = np.load(Path(args.dataset) / "Mean.npy"), np.load(Path(args.dataset) / "Std.npy")
        return T2MEvaluator.load(tar, args.glove, mean, std, args.dataset_kind)
    raise ParcoError(f"unknown evaluator {spec!r}; expected corpus, corpus:PATH or t2m:DIR")


def _train(args, log) -> dict:
    from parco.eval.testset import load_test_items

    root = Path(args.dataset)
    mean, std = np.load(root / "Mean.npy"), np.load(root / "Std.npy")
    out = {}
    if args.train_evaluator:
        from parco.eval.corpus_evaluator import train_corpus_evaluator
        items = load_test_items(root, "train", args.dataset_kind)
        ev, info = train_corpus_evaluator(items, mean, std, steps=args.steps, seed=args.seed,
                                          max_seconds=args.max_seconds, log=log, threads=args.threads)
        ev.save(args.train_evaluator, extra=info | {"dataset": str(root)})
        out["evaluator"] = info
        log(f"corpus evaluator -> {args.train_evaluator} ({info['steps']} steps, {info['seconds']} s)")
    if args.train_classifier:
        from parco.eval.part_classifier import train_part_classifier
        from parco.eval.part_control import load_labelled_clips
        clips = load_labelled_clips(root, "train", args.dataset_kind)
        if not clips:
            raise ParcoError(f"{root}: no per-part labels found for the train split (expected labels/NAME.json)")
        clf, info = train_part_classifier([c.motion for c in clips], [c.labels for c in clips], mean, std,
                                          steps=args.steps, seed=args.seed, max_seconds=args.max_seconds, log=log,
                                          threads=args.threads)
        clf.save(args.train_classifier, extra=info | {"dataset": str(root)})
        out["classifier"] = info
        log(f"part classifier -> {args.train_classifier} ({info['steps']} steps, {info['seconds']} s)")
    return out


def _sources(args, bundle, sampling):
    from parco.eval import sources as S

    wanted = ["real", "vq", "model"] if args.source == "auto" else [s for s in args.source.split(",") if s]
    if wanted == ["none"]:
        return []
    out = []
    for name in wanted:
        if name == "real":
            out.append(S.RealSource())
        elif name == "vq":
            out.append(S.VQReconSource(bundle))
        elif name == "model":
            if bundle.transformer is not None:
                out.append(S.ModelSource(S.CheckpointGenerator(bundle, sampling=sampling), name=args.model_name))
            elif args.source != "auto":
                raise ParcoError(f"{args.checkpoint}: no transformer in this checkpoint; --source model is impossible")
        else:
            raise ParcoError(f"unknown source {name!r}; expected real, vq, model or none")
    return out


def sampling_of(args):
    """The ``model_zoo.Sampling`` of the sampling flags (checked: a bad value is a one-line error); its None fields
    take the official sampler's values (``CheckpointGenerator``)."""
    from parco.model_zoo import Sampling

    if args.rerank < 1:
        raise ParcoError(f"--rerank must be >= 1 (1 = no reranking), got {args.rerank}")
    return Sampling.from_args(args)


def sampling_record(how, bundle=None, name: str = "") -> dict:
    """The sampling ``how`` the generated rows use, as recorded in the results JSON (resolved against the checkpoint,
    official values for its None fields, when one with a transformer is given)."""
    from parco.model_zoo import OFFICIAL_SAMPLING

    if bundle is not None and bundle.transformer is not None:
        return dataclasses.asdict(how.resolve(bundle.extra, name, official=True))
    # nothing is sampled: the flags as given, None read as the official values (the draw: at the guidance scale)
    rec = {k: OFFICIAL_SAMPLING[k] if v is None and k in OFFICIAL_SAMPLING else v
           for k, v in dataclasses.asdict(how).items()}
    return {**rec, "draw": rec["guidance"] if rec["draw"] is None else rec["draw"]}


def sampling_note(bundle, sampling, name) -> str | None:
    """The line that says eval samples with the official value of a setting the checkpoint recommends otherwise
    (``sampling``'s fields left None only; None when nothing differs)."""
    from parco.model_zoo import OFFICIAL_SAMPLING, Sampling

    if bundle is None or bundle.transformer is None:
        return None
    sampling = sampling or Sampling()
    rec = sampling.resolve(bundle.extra, name)
    official, recommended = [], []
    for key, said, flag in (("guidance", "guidance 1", "--guidance {:g}"), ("stop", "stop rule any", "--stop {}"),
                            ("top_k", "every id (no top-k)", "--top-k {}"),
                            ("contrast", "no side contrast", "--side-contrast {:g}"),
                            ("mirror", "no mirror coupling", "--mirror-arms {:g}"),
                            ("draw", "the plain guided draw", "--draw-guidance {:g}")):
        official_value = rec.guidance if key == "draw" else OFFICIAL_SAMPLING[key]
        if getattr(sampling, key) is None and getattr(rec, key) != official_value:
            official.append(said)
            recommended.append(flag.format(getattr(rec, key)))
    if sampling.draw is None and rec.draw != rec.guidance and sampling.draw_tokens is None \
            and rec.draw_tokens is not None:
        recommended.append(f"--draw-tokens {rec.draw_tokens}")          # the tokens the recommended draw weighs
    if not official:
        return None
    return (f"note: sampling with {' and '.join(official)} (the official protocol); {name} recommends "
            f"{' '.join(recommended)}, which `parco generate` and `parco run` use: pass it to measure those")


def main(args) -> int:
    from parco.eval.threads import torch_threads

    with torch_threads(args.threads):
        return _main(args)


def _main(args) -> int:
    from parco.contract import save_json
    from parco.eval import protocol as P

    log = _log(args)
    how = sampling_of(args)  # a bad sampling flag fails before anything loads
    results: dict = {"schema": "EvalResults/1", "dataset": str(args.dataset), "split": args.split}
    if args.train_evaluator or args.train_classifier:
        results["training"] = _train(args, log)
        if args.output:
            save_json(args.output, results)
        return 0
    from parco.eval import sources as S
    from parco.eval.sources import load_bundle
    from parco.eval.testset import load_test_items

    wanted = {"real", "vq", "model"} if args.source == "auto" else set(args.source.split(","))
    needs_model = bool(wanted & {"vq", "model"}) or args.part_accuracy or args.left_right
    bundle = load_bundle(args.checkpoint) if needs_model else None
    if note := sampling_note(bundle, how, args.checkpoint):
        log(note)
    results |= {"checkpoint": str(args.checkpoint), "evaluator": args.evaluator,
                "sampling": sampling_record(how, bundle, str(args.checkpoint))}
    sources = _sources(args, bundle, how) if args.source != "none" else []
    if sources:
        evaluator = load_evaluator(args.evaluator, args)
        items = load_test_items(args.dataset, args.split, args.dataset_kind)
        cfg = P.ProtocolConfig(replications=args.replications, mm_replications=args.mm_replications,
                               mm_generations=args.mm_generations, mm_max_texts=args.mm_texts, seed=args.seed)
        rows, results["rows"] = [], {}
        for src in sources:
            t0 = time.time()
            no_mm = P.ProtocolConfig(**(cfg.__dict__ | {"mm_replications": 0}))
            is_model = not isinstance(src, (S.RealSource, S.VQReconSource))
            rep = P.evaluate(evaluator, items, src, cfg if is_model else no_mm,
                             progress=None if args.quiet else (lambda m: print(f"\r{src.name}: {m}", end="",
                                                                               file=sys.stderr, flush=True)))
            log(f"\n{src.name}: {time.time() - t0:.1f} s")
            if not rows:
                rows.append(("Ground truth (loader)", rep.summary("gt")))
            rows.append((src.name, rep.summary("gen")))
            results["rows"][src.name] = rep.to_dict() | {"seconds": round(time.time() - t0, 1)}
        print(f"evaluator {evaluator.name}, {len(items)} test items, {args.replications} replications "
              f"(±: 95% interval)")
        print(P.format_table(rows))
    if args.part_accuracy or args.left_right:
        results |= _part_control(args, bundle, how, log)
    if args.output:
        save_json(args.output, results)
        log(f"results -> {args.output}")
    return 0


def _part_control(args, bundle, sampling, log) -> dict:
    from parco.eval import part_control as PC
    from parco.eval.part_classifier import PartClassifier
    from parco.eval.sources import CheckpointGenerator, RerankedGenerator, VQReconSource

    clf = PartClassifier.load(args.classifier)
    gen = CheckpointGenerator(bundle, sampling=sampling)
    out: dict = {"part_control_sampling": dataclasses.asdict(gen.sampling) | {"rerank": args.rerank}}
    if args.rerank > 1:  # the product pipeline's pick, reported apart from the model's own numbers
        gen = RerankedGenerator(gen, args.rerank)
    vq = VQReconSource(bundle).reconstruct
    test = PC.load_labelled_clips(args.dataset, args.split, args.dataset_kind)
    if args.part_accuracy:
        held = [c for c in test if c.heldout] or test
        # vq_heldout: the same prompts' real motions through the VQ-VAE (the ceiling of any model on it)
        for label, clips, g, rec in (("real_heldout", held, None, None), ("vq_heldout", held, None, vq),
                                     ("generated_heldout", held, gen.generate, None),
                                     ("real_test", test, None, None), ("generated_test", test, gen.generate, None)):
            t0 = time.time()
            out.setdefault("part_accuracy", {})[label] = r = PC.part_accuracy(clf, clips, g, seed=args.seed,
                                                                             max_prompts=400, reconstruct=rec)
            print(f"part accuracy [{label}]: parts {r['part_accuracy']:.3f}, active parts "
                  f"{r['active_part_accuracy']:.3f}, whole prompts {r['prompt_accuracy']:.3f}, "
                  f"action recall {r['action_recall']:.3f} ({r['prompts']} prompts, {time.time() - t0:.0f} s)")
    if args.left_right:
        pool = PC.left_right_pool(args.dataset, test, args.dataset_kind)
        r = PC.left_right_exchange(clf, pool, gen.generate, n_prompts=args.left_right, seed=args.seed)
        out["left_right"] = r
        print(f"left-right exchange: {r['success']:.3f} both prompts right, {r['success_swapped_only']:.3f} "
              f"swapped prompt right, {r['success_side_only']:.3f} sides right ignoring the action "
              f"({r['prompts']} prompts)")
    return out
