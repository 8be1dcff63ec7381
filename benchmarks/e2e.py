"""End-to-end timing of `parco run` (issue: whole run <= 10 s for a 5 s motion, plus real-time streaming).

Runs the CLI in fresh interpreters (so model loading and imports are counted), once per seed,
and prints one row per run (the stage it stopped at and why, the balance mode's gait plan and
retime factor), then per-stage medians and the whole wall time.  A run whose dynamic-gait plan
fails the check re-plans once with the static gait (``parco.pipeline.needs_static_fallback``);
its retarget and check times are the sums of both tries; so are those of a run whose candidate fails
and the next one is tried (every candidate's dynamic gait in ranking order, then the static gait of those
whose dynamic plan failed; column "cand": the candidate used, "+N": after N failed attempts).
``--configs default,clean1,raw`` runs every seed in each configuration side by side (the default; the
foot cleanup with a single sample; no foot cleanup).

    python benchmarks/e2e.py [--seeds 0-4] [--length 5 | --length model] [--text "..."]
                             [--stream virtual|none] [--configs default,clean1,raw]
"""
from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("generate", "cleanup", "retarget", "check", "stream", "total")


# name -> extra `parco run` arguments
CONFIGS = {"default": [], "clean1": ["--candidates", "1"], "raw": ["--no-foot-cleanup"]}
LABELS = {"default": "default (foot cleanup, 4 candidates)", "clean1": "foot cleanup, 1 sample",
          "raw": "no foot cleanup (raw model output)"}


def one_run(text: str, length: str, seed: int, out: Path, stream: str, extra: list[str]) -> tuple[float, dict]:
    cmd = [sys.executable, "-m", "parco.cli", "run", text, "--out", str(out), "--seed", str(seed), "--stream", stream]
    if length != "model":
        cmd += ["--length", length]
    cmd += extra
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    times: dict = {"failed": None, "frames": None, "gait": None, "retime": None, "cand": None}
    if proc.returncode != 0:
        last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"
        times["failed"] = last
    for line in proc.stdout.splitlines():
        m = re.match(r"\s+(\w+)\s+(?:FAILED after\s+)?([\d.]+) s", line)   # a failed stage's time counts too
        if m and m.group(1) in STAGES:      # a re-planned run has two retarget and check lines: summed
            times[m.group(1)] = times.get(m.group(1), 0.0) + float(m.group(2))
        if re.match(r"\s+retarget\s", line):
            g = re.search(r"\(balance[^,)]*, (\w+) gait( \(fallback\))?\)", line)
            r = re.search(r"retime x([\d.]+)", line)
            times["gait"] = (g.group(1) + ("*" if g.group(2) else "")) if g else "none"
            times["retime"] = float(r.group(1)) if r else None
        f = (re.match(r"\s+generate\s+[\d.]+ s\s+(\d+) frames", line)
             or re.match(r"\s+(?:cleanup\s+[\d.]+ s|next|static)\s+candidate (\d+) of \d+(?: \(rank \d+\))?, "
                         r"(\d+) frames", line))
        if f:
            times["frames"] = int(f.groups()[-1])
            if len(f.groups()) == 2:
                tries = 0 if times["cand"] is None else int(times["cand"].split("+")[1]) + 1
                times["cand"] = f"{f.group(1)}+{tries}"
    return wall, times


def _seeds(spec: str) -> list[int]:
    if "-" in spec:
        a, b = spec.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in spec.split(",")]


def _outcome(times: dict) -> str:
    if not times["failed"]:
        return "PASS"
    m = re.search(r"stage '(\w+)' failed: (.*)", times["failed"])
    if not m:
        return times["failed"][:90]
    why = m.group(2).split(" -> ")[0].split(" (outputs so far")[0]
    why = re.sub(r"; pass --keep-going.*", "", why)
    return f"{m.group(1)}: {why[:100]}"


def report(label: str, runs: list[tuple[int, float, dict]], args) -> None:
    ok = [r for r in runs if not r[2]["failed"]]
    print(f"\n== {label}: {len(ok)}/{len(runs)} completed every stage "
          f"(text={args.text!r}, length={args.length}, stream={args.stream})")
    print(f"{'seed':>4} {'frames':>6} {'wall s':>7} {'gait':>9} {'retime':>6} {'cand':>5}  outcome   (gait*: static "
          f"fallback after the dynamic plan failed the check; cand: the candidate used +N after N failed)")
    for seed, wall, t in runs:
        rt = f"x{t['retime']:.2f}" if t["retime"] is not None else "?"
        print(f"{seed:>4} {str(t['frames'] or '?'):>6} {wall:7.2f} {str(t['gait']):>9} {rt:>6} {t['cand'] or '-':>5}  "
              f"{_outcome(t)}")
    print(f"{'stage':<10} {'median s':>9} {'min s':>7} {'max s':>7} {'runs':>5}")
    for s in STAGES:
        v = [t[s] for _, _, t in runs if s in t]
        if v:
            print(f"{s:<10} {statistics.median(v):9.2f} {min(v):7.2f} {max(v):7.2f} {len(v):5d}")
    if not ok:
        print("no run completed every stage: no whole-run timing")
        return
    walls = [w for _, w, _ in ok]
    stream = statistics.median([t.get("stream", 0.0) for _, _, t in ok])
    wall = statistics.median(walls)
    print(f"{'wall':<10} {wall:9.2f} {min(walls):7.2f} {max(walls):7.2f} {len(walls):5d}   (completed runs only)")
    print(f"wall without streaming: {wall - stream:.2f} s (target <= 10 s); whole wall {wall:.2f} s (target <= 15 s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-2", help="seed range a-b or list a,b,c (default 0-2)")
    ap.add_argument("--runs", type=int, default=None, help="shorthand for --seeds 0-(N-1)")
    ap.add_argument("--length", default="5", help="seconds, or 'model' to let the model decide (default 5)")
    ap.add_argument("--text", default="a person walks forward and waves with the left hand")
    ap.add_argument("--stream", default="virtual", help="virtual (real-time, default) or none")
    ap.add_argument("--configs", default="default",
                    help=f"comma-separated, side by side: {', '.join(f'{k} ({v})' for k, v in LABELS.items())}")
    ap.add_argument("--compare-cleanup", action="store_true", help="shorthand for --configs default,raw")
    args = ap.parse_args()
    seeds = list(range(args.runs)) if args.runs else _seeds(args.seeds)
    names = ["default", "raw"] if args.compare_cleanup else args.configs.split(",")
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        ap.error(f"unknown config(s) {', '.join(unknown)}; expected {', '.join(CONFIGS)}")
    results: dict[str, list] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            for n in names:      # interleaved, so every configuration sees the same machine load
                wall, times = one_run(args.text, args.length, seed, Path(tmp) / f"{seed}_{n}", args.stream,
                                      CONFIGS[n])
                results[n].append((seed, wall, times))
    for n in names:
        report(LABELS[n], results[n], args)


if __name__ == "__main__":
    main()
