"""Stage 1: train the part VQ-VAEs (``parco train vq``; reference §3.5).

Data: train-split clips with at least ``window`` (64) frames; each sample is a random
``window``-frame crop of a random clip, z-scored with the dataset's Mean/Std, then split
into parts. Optimiser AdamW, betas (0.9, 0.99), weight decay 0; ``warmup`` steps of
linear warm-up, then ``iters`` steps with the learning rate multiplied by ``gamma`` at
each milestone (official: batch 256, lr 2e-4, warm-up 999, 300 000 steps, milestone
200 000, gamma 0.05). Every ``val_every`` steps: reconstruction loss on fixed val
windows (also before the first step), ``last`` checkpoint, and ``best`` when the val loss improved.

Under DDP the EMA codebook buffers are broadcast from rank 0 at every forward (DDP's
default), so rank 0's codebook statistics are the ones kept.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from parco.train import loop
from parco.errors import ContractError, ParcoError
from parco.train.ckpt import load_bundle, save_bundle
from parco.train.run_io import RunDir
from parco.train.source import Dataset, load_split, split_parts


@dataclass(frozen=True)
class VQTrainConfig:
    data: str
    out: str
    preset: str = "paper"
    partition: str = "six"
    batch: int = 256
    window: int = 64
    lr: float = 2e-4
    warmup: int = 999
    iters: int = 300_000
    milestones: tuple[int, ...] = (200_000,)
    gamma: float = 0.05
    seed: int = 123
    val_every: int = 1000
    log_every: int = 50
    val_windows: int = 256
    overrides: tuple[str, ...] = ()  # "key=value" model-config fields on top of the preset
    device: str = "auto"
    threads: int | None = None  # torch CPU threads (1 is fastest on a shared, oversubscribed CPU)
    amp: bool = True
    cpu_amp: bool = False      # bf16 autocast on CPU too (loop.autocast; ~2x on CPUs with native bf16)
    progress: bool = True
    limit: int | None = None  # use at most this many clips per split (quick runs)
    init: str | None = None   # start from this checkpoint's VQ-VAE weights and codebooks (fresh optimiser)
    freeze_encoder: bool = False   # with init: train the decoders only (encoders and codebooks fixed: same code ids)


def sample_windows(ds: Dataset, idx: np.ndarray, starts: np.ndarray, window: int) -> np.ndarray:
    """(B, window, D) normalised crops: clip ``idx[b]`` from frame ``starts[b]``."""
    out = np.stack([ds.clips[i].features[s:s + window] for i, s in zip(idx, starts)])
    return (out - ds.mean) / ds.std


def random_batch(ds: Dataset, rng: np.random.Generator, batch: int, window: int) -> np.ndarray:
    idx = rng.integers(0, len(ds.clips), size=batch)
    starts = np.array([rng.integers(0, len(ds.clips[i].features) - window + 1) for i in idx])
    return sample_windows(ds, idx, starts, window)


def fixed_val_windows(ds: Dataset, n: int, window: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 999])
    return random_batch(ds, rng, n, window)


def to_parts(x: np.ndarray, kind: str, partition: str, device) -> dict[str, torch.Tensor]:
    t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    return {k: v.contiguous().to(device) for k, v in split_parts(t, kind, partition).items()}


@torch.no_grad()
def validate(model, val_x: np.ndarray, kind: str, partition: str, device, batch: int = 256) -> dict[str, float]:
    """Mean val losses (eval mode: no EMA update) over fixed windows."""
    was = model.training
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    for i in range(0, len(val_x), batch):
        chunk = val_x[i:i + batch]
        _, losses = model(to_parts(chunk, kind, partition, device))
        for k, v in losses.scalars().items():
            if not k.startswith("perplexity"):
                sums[k] = sums.get(k, 0.0) + v * len(chunk)
        n += len(chunk)
    model.train(was)
    return {f"val_{k}": v / n for k, v in sums.items()}


def init_vq(path: str, model, train: Dataset, latents_per_batch: int) -> None:
    """Copy the VQ-VAE of checkpoint ``path`` (weights and codebooks) into ``model`` and warm-start the EMA.

    The source must have the same model config, dataset kind and Mean/Std as this run: a fine-tune on
    more clips (``parco corpus extend`` keeps the base corpus's statistics) then starts from the source's
    exact reconstructions and codes. A checkpoint holds no EMA statistics, so every code starts alive with
    the mean count of one batch (``latents_per_batch / K``): the code ids then drift with training instead
    of being renumbered at once by the official first-batch re-initialisation. A transformer trained on the
    old ids needs retraining after a long fine-tune; ``freeze_encoder`` keeps them exactly."""
    source = load_bundle(path, with_transformer=False)
    if source.dataset != train.kind:
        raise ContractError(path, f"--init checkpoint is for dataset {source.dataset}, this run's is {train.kind}")
    if source.vqvae.cfg != model.cfg:
        diff = sorted(k for k, v in vars(model.cfg).items() if getattr(source.vqvae.cfg, k, None) != v)
        raise ContractError(path, f"--init checkpoint's VQ-VAE config differs in {', '.join(diff)}; "
                                  "pass the same --preset/--partition/--set values it was trained with")
    if not (np.allclose(source.mean, train.mean) and np.allclose(source.std, train.std)):
        raise ContractError(path, "--init checkpoint's Mean/Std differ from this dataset's; fine-tune on data "
                                  "with the same statistics (e.g. `parco corpus extend` of its corpus)")
    model.load_state_dict(source.vqvae.state_dict())
    for part in model.parts.values():
        part.quantizer.warm_start(latents_per_batch / part.quantizer.codebook_size)


def freeze_codes(model) -> None:
    """Fix every part's encoder and codebook, so the code ids of any clip (and a transformer trained on them)
    stay exactly valid while the decoders learn."""
    for part in model.parts.values():
        part.encoder.requires_grad_(False)
        part.quantizer.frozen = True


def train_vq(cfg: VQTrainConfig, *, resume: bool = False) -> Path:
    """Run stage-1 training; returns the run directory (``best``/``last`` checkpoints inside)."""
    from parco.config import VQConfig
    from parco.vqvae import ParCoVQVAE

    if cfg.freeze_encoder and not cfg.init:
        raise ParcoError("--freeze-encoder trains the decoders of a trained VQ-VAE: pass --init CKPT")
    dist = loop.Dist.setup(cfg.device, cfg.threads)
    if dist.is_main:
        loop.warn_cpu_amp(dist.device, cfg.cpu_amp)
    train = load_split(cfg.data, "train", min_frames=cfg.window, limit=cfg.limit)
    val = load_split(cfg.data, "val", min_frames=cfg.window, limit=cfg.limit)
    run = RunDir(cfg.out, "vq", cfg, is_main=dist.is_main)
    vq_cfg = VQConfig.preset(cfg.preset, **({"parts": cfg.partition} | loop.parse_overrides(cfg.overrides)))
    torch.manual_seed(cfg.seed)
    model = ParCoVQVAE(vq_cfg, train.kind).to(dist.device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(0.9, 0.99), weight_decay=0.0)
    state = loop.RunState()
    if resume and run.has_state():
        state = run.resume(model, opt)
    elif cfg.init:
        init_vq(cfg.init, model, train, cfg.batch * (cfg.window // vq_cfg.rate))
    if cfg.freeze_encoder:
        freeze_codes(model)
    net = dist.wrap(model)
    val_x = fixed_val_windows(val, cfg.val_windows, cfg.window, cfg.seed)
    total = cfg.warmup + cfg.iters
    meta = {"dataset": train.kind, "partition": cfg.partition, "window": cfg.window, "init": cfg.init,
            "freeze_encoder": cfg.freeze_encoder}

    def checkpoint(name: str) -> None:
        save_bundle(run.path / name, vq=model, mean=train.mean, std=train.std, meta=meta | {"step": state.step})

    def evaluate_and_save() -> None:
        if dist.is_main:
            metrics = validate(model, val_x, train.kind, cfg.partition, dist.device)
            improved = metrics["val_total"] < state.best
            if improved:
                state.best, state.best_step = metrics["val_total"], state.step
                checkpoint("best")
            checkpoint("last")
            run.log_val({"step": state.step} | metrics | {"best": int(improved)})
            run.save_state(state, opt, model)
        dist.barrier()

    if state.step == 0:
        evaluate_and_save()
    bar = loop.progress(total, state.step, cfg.progress and dist.is_main, "train vq")
    net.train()
    while state.step < total:
        step = state.step
        rng = loop.step_rng(cfg.seed, dist.rank, step)
        parts = to_parts(random_batch(train, rng, cfg.batch, cfg.window), train.kind, cfg.partition, dist.device)
        lr = loop.lr_at(step, cfg.lr, warmup=cfg.warmup, milestones=cfg.milestones, gamma=cfg.gamma)
        loop.set_lr(opt, lr)
        with loop.autocast(dist.device, cfg.amp, cpu=cfg.cpu_amp):
            _, losses = net(parts)
        opt.zero_grad(set_to_none=True)
        losses.total.backward()
        opt.step()
        state.step += 1
        bar.update(1)
        if dist.is_main and (state.step % cfg.log_every == 0 or state.step == total):
            with warnings.catch_warnings():  # VQLosses.scalars() calls float() on graph tensors
                warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad")
                row = {"step": state.step, "lr": lr} | losses.scalars()
            run.log_train(row)
            bar.set_postfix(loss=f"{row['total']:.4f}")
        if state.step % cfg.val_every == 0 or state.step == total:
            evaluate_and_save()
    bar.close()
    dist.close()
    return run.path
