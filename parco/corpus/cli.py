"""``parco corpus build OUT_DIR --clips N --seed S``, ``parco corpus extend BASE EXTRA OUT`` and
``parco corpus stats DIR``."""
from __future__ import annotations

import argparse
import json


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Build or describe the procedural motion corpus "
                                "(HumanML3D directory layout).")
    sub = p.add_subparsers(dest="action", required=True)
    b = sub.add_parser("build", help="generate a corpus into OUT_DIR")
    b.add_argument("out_dir")
    b.add_argument("--clips", type=int, default=1000, help="number of clips incl. mirrors (default 1000)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--jobs", type=int, default=None, help="worker processes (default: min(2, CPUs))")
    b.add_argument("--heldout-rate", type=float, default=0.08,
                   help="share of clips forced to show a held-out composition (test split only)")
    b.add_argument("--no-features", action="store_true", help="write joints, texts and labels only")
    b.add_argument("--redraw", type=int, default=0, metavar="K",
                   help="K > 0: the clips, splits and captions of --seed with their motion drawn again (K-th draw; "
                        "what each caption says kept): a second real draw for the same texts (default 0: off)")
    e = sub.add_parser("extend", help="BASE's corpus with EXTRA's train clips added to its train split "
                                      "(val, test, Mean/Std and held-out list stay BASE's)")
    e.add_argument("base")
    e.add_argument("extra", help="another build (e.g. another --seed); only its train split is used")
    e.add_argument("out")
    e.add_argument("--tag", type=int, default=1, help="digit replacing the leading 0 of EXTRA's clip numbers "
                                                      "(default 1)")
    s = sub.add_parser("stats", help="print corpus statistics")
    s.add_argument("dir")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def main(args) -> int:
    if args.action == "build":
        from parco.corpus.build import CorpusConfig, build_corpus
        cfg = CorpusConfig(clips=args.clips, seed=args.seed, heldout_rate=args.heldout_rate,
                           features=not args.no_features, redraw=args.redraw)
        build_corpus(args.out_dir, cfg, jobs=args.jobs)
        return 0
    if args.action == "extend":
        from parco.corpus.extend import extend_corpus
        extend_corpus(args.base, args.extra, args.out, tag=args.tag)
        return 0
    from parco.corpus.stats import corpus_stats, format_stats
    stats = corpus_stats(args.dir)
    print(json.dumps(stats, indent=1) if args.json else format_stats(stats))
    return 0
