"""Shared training-loop machinery: schedules, distributed setup, AMP, metrics log, resume state.

* ``lr_at`` — the official schedules: linear warm-up ``base * (s + 2) / (warmup + 2)``
  for the first ``warmup`` steps (T2M-GPT's ``update_lr_warm_up``: iteration n = s + 1
  gets ``lr * (n + 1) / (warmup + 2)``), then MultiStepLR: ``base * gamma ** (number of
  milestones <= steps since warm-up)``.
* ``Dist`` — ``torchrun`` environment (RANK / WORLD_SIZE / LOCAL_RANK); NCCL on CUDA,
  gloo on CPU; a single process when the variables are absent.
* ``autocast`` — bf16 autocast (no gradient scaler needed): on CUDA unless disabled, on CPU only when asked
  (``cpu=True``: about 2 x per step on CPUs with native bf16, AVX512-BF16 or AMX; slower on others, so
  ``cpu_bf16_native`` says which this one is).
* ``CSVLog`` — append-only CSV, one row per event, header fixed by the first row.
* ``RunState`` — step and best validation metric (saved by ``parco.train.run_io``).
* ``step_rng`` — every step draws its data from ``Generator([seed, rank, step])`` and
  reseeds torch (dropout) the same way, so a resumed run repeats an uninterrupted one.
"""
from __future__ import annotations

import contextlib
import csv
import io
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from parco.contract import atomic_write_bytes


def lr_at(step: int, base: float, *, warmup: int = 0, milestones: tuple[int, ...] = (), gamma: float = 0.05) -> float:
    """Learning rate of optimiser step ``step`` (0-based)."""
    if step < warmup:
        return base * (step + 2) / (warmup + 2)
    main = step - warmup
    return base * gamma ** sum(main >= m for m in milestones)


def parse_overrides(items: tuple[str, ...] | list[str]) -> dict:
    """``("width=32", "fuse=false")`` -> ``{"width": 32, "fuse": False}`` (values parsed as JSON, else str)."""
    import json

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            from parco.errors import ParcoError

            raise ParcoError(f"--set {item!r}: expected KEY=VALUE, e.g. --set width=32")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def step_rng(seed: int, rank: int, step: int) -> np.random.Generator:
    torch.manual_seed((seed * 1_000_003 + rank * 7_919 + step) % (2 ** 63))
    return np.random.default_rng([seed, rank, step])


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def setup(cls, device: str = "auto", threads: int | None = None) -> "Dist":
        if threads:
            torch.set_num_threads(int(threads))
        use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
        dev = torch.device(f"cuda:{local}" if use_cuda else "cpu")
        if use_cuda:
            torch.cuda.set_device(dev)
        if world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
        return cls(rank, world, local, dev)

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        if self.world == 1:
            return model
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids)

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()

    def close(self) -> None:
        if self.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def autocast(device: torch.device, enabled: bool, *, cpu: bool = False):
    """bf16 autocast for a training step: on CUDA when ``enabled``, on CPU when ``enabled and cpu``."""
    if enabled and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    if enabled and cpu and device.type == "cpu":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def cpu_bf16_native() -> bool | None:
    """Whether this CPU computes bf16 natively (oneDNN's check: AVX512-BF16 or AMX); None when torch cannot say."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return None


def warn_cpu_amp(device: torch.device, cpu_amp: bool) -> None:
    """One stderr line when ``--cpu-amp`` is asked for on a CPU without native bf16 (it runs, only slower)."""
    if cpu_amp and device.type == "cpu" and cpu_bf16_native() is False:
        print("warning: --cpu-amp: this CPU has no native bf16 (AVX512-BF16 or AMX), so bf16 autocast is "
              "likely slower than float32 here; drop --cpu-amp", file=sys.stderr)


class CSVLog:
    """Append rows (dicts) to a CSV file; the first row written fixes the columns."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fields: list[str] | None = None
        if self.path.is_file() and self.path.stat().st_size:
            with self.path.open() as f:
                self._fields = next(csv.reader(f), None)

    def write(self, row: dict) -> None:
        if self._fields is None:
            self._fields = list(row)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(self._fields)
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k, "")) for k in self._fields])

    def read(self) -> list[dict[str, str]]:
        if not self.path.is_file():
            return []
        with self.path.open() as f:
            return list(csv.DictReader(f))

    def drop_after(self, step: int) -> int:
        """Remove the rows logged after ``step`` (a resumed run logs those steps again); returns
        how many were removed.  The file is rewritten atomically, so a crash keeps the old one."""
        rows = self.read()
        keep = [r for r in rows if not r.get("step", "").isdigit() or int(r["step"]) <= step]
        if len(keep) == len(rows):
            return 0
        text = io.StringIO(newline="")
        writer = csv.writer(text)
        writer.writerow(self._fields)
        writer.writerows([r.get(k, "") for k in self._fields] for r in keep)
        atomic_write_bytes(self.path, lambda f: f.write(text.getvalue().encode()))
        return len(rows) - len(keep)


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


@dataclass
class RunState:
    """Position of a run: optimiser steps taken and the best validation metric so far."""

    step: int = 0
    best: float = float("inf")
    best_step: int = -1


def progress(total: int, initial: int, enabled: bool, desc: str):
    """tqdm bar on the main process (disabled elsewhere or when ``enabled`` is False)."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, desc=desc, dynamic_ncols=True,
                mininterval=2.0)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model
