"""Print Markdown tables from ``parco eval -o results.json`` files (for docs/results.md).

    python benchmarks/eval_tables.py results.json [more.json ...]

Metric rows in the paper's format (mean ± 95 % half-interval over replications),
then part accuracy and left-right exchange when present. Numbers are copied from the
JSON as measured; nothing is recomputed.
"""
from __future__ import annotations

import json
import sys

COLS = (("top1", "Top-1 ↑"), ("top2", "Top-2 ↑"), ("top3", "Top-3 ↑"), ("fid", "FID ↓"),
        ("mm_dist", "MM-Dist ↓"), ("diversity", "Diversity →"), ("mmodality", "MModality ↑"))


def cell(m: dict | None) -> str:
    return "-" if not m else f"{m['mean']:.3f} ± {m['conf95']:.3f}"


def is_official(sampling: dict) -> bool:
    """The paper protocol's sampling: categorical, every id, temperature 1, any-part End, no guidance (older result
    files record no top-k as None and may lack guidance)."""
    from parco.model_zoo import OFFICIAL_SAMPLING

    return (not sampling.get("greedy") and sampling.get("temperature", 1.0) == 1.0
            and all(sampling.get(k) in (None, v) for k, v in OFFICIAL_SAMPLING.items()))


def metric_table(results: list[dict]) -> str:
    lines = ["| Method | " + " | ".join(c for _, c in COLS) + " | reps |", "|---" * (len(COLS) + 2) + "|"]
    gt_done = False
    for res in results:
        smp = res.get("sampling") or {}
        note = "" if not smp or is_official(smp) else \
            " (sampling: " + ", ".join(f"{k} {v}" for k, v in smp.items()) + ")"
        for name, row in res.get("rows", {}).items():
            if not gt_done:
                gt = row["ground_truth"]
                lines.append("| Ground truth (loader pass) | " + " | ".join(cell(gt.get(k)) for k, _ in COLS)
                             + f" | {row['config']['replications']} |")
                gt_done = True
            label = name + (note if name not in ("Real motion", "VQ-VAE reconstruction") else "")
            lines.append(f"| {label} | " + " | ".join(cell(row["metrics"].get(k)) for k, _ in COLS)
                         + f" | {row['config']['replications']} |")
    return "\n".join(lines)


def part_tables(results: list[dict]) -> str:
    out = []
    for res in results:
        pc = res.get("part_control_sampling")
        if pc and pc.get("rerank", 1) > 1:
            out.append(f"Product pipeline ({pc['rerank']} candidates reranked by the corpus evaluator), "
                       "not the model's own numbers:")
        if pc and not is_official(pc):
            out.append("Sampling: " + ", ".join(f"{k} {v}" for k, v in pc.items() if k != "rerank")
                       + " (the official protocol: categorical, temperature 1, any-part End)")
        pa = res.get("part_accuracy")
        if pa:
            out += ["| Prompts | n | part acc. | active-part acc. | whole prompt | action recall |",
                    "|---|---|---|---|---|---|"]
            for label, r in pa.items():
                out.append(f"| {label} | {r['prompts']} | {r['part_accuracy']:.3f} | {r['active_part_accuracy']:.3f}"
                           f" | {r['prompt_accuracy']:.3f} | {r['action_recall']:.3f} |")
            out.append("")
            out += ["| Prompts | " + " | ".join(pa[next(iter(pa))]["per_part"]) + " |",
                    "|---" * (1 + len(pa[next(iter(pa))]["per_part"])) + "|"]
            for label, r in pa.items():
                out.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in r["per_part"].values()) + " |")
            out.append("")
        lr = res.get("left_right")
        if lr:
            out.append(f"Left-right exchange: {lr['prompts']} prompts, success (both prompts right) "
                       f"{lr['success']:.3f}, swapped prompt right {lr['success_swapped_only']:.3f}")
    return "\n".join(out)


def main(paths: list[str]) -> None:
    results = [json.loads(open(p).read()) for p in paths]
    print(metric_table(results))
    print()
    print(part_tables(results))


if __name__ == "__main__":
    main(sys.argv[1:])
