#!/usr/bin/env bash
# Evaluation runs behind docs/results.md (embedded corpus, CPU, one torch thread).
#   benchmarks/eval_embedded.sh CHECKPOINT DATASET OUT_PREFIX [REPLICATIONS] [SOURCES] [RERANK]
# 1) the metrics table (real motion, VQ reconstruction, generated; MModality in the first
#    replication on the first 64 texts), 2) part accuracy + left-right exchange on 100 prompts,
#    both with the official sampling (categorical, T = 1, any-part End); 3) with RERANK = N > 1, part
#    control of the product pipeline's pick of N candidates (parco run's ranking: corpus-evaluator text
#    match behind the balance gate). Not a model metric, and no R-precision/FID: the corpus evaluator chose it.
set -euo pipefail
ckpt=$1; data=$2; out=$3; reps=${4:-5}; sources=${5:-auto}; rerank=${6:-0}
parco eval --checkpoint "$ckpt" --dataset "$data" --evaluator corpus --source "$sources" \
    --replications "$reps" --mm-replications 1 --mm-texts 64 --threads 1 -q -o "${out}_metrics.json"
parco eval --checkpoint "$ckpt" --dataset "$data" --source none --part-accuracy --left-right 100 \
    --threads 1 -q -o "${out}_part.json"
if [ "$rerank" -gt 1 ]; then
    parco eval --checkpoint "$ckpt" --dataset "$data" --source none --part-accuracy --left-right 100 \
        --rerank "$rerank" --threads 1 -q -o "${out}_part_rerank${rerank}.json"
fi
