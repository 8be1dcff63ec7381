"""Stage 2: train the part-coordinated transformer (``parco train t2m``; reference §4.5).

Items: every tokenised train clip with its whole-clip captions (one random caption per
sample), plus one item per time-ranged caption, whose tokens are the slice
``[int(f * fps / 4) : int(t * fps / 4)]`` (empty slices skipped). Text conditions are
computed once for all captions by the checkpoint's text encoder (frozen) and cached in
``<out>/text_features.pt``. Each step builds the official batch (``t2m_data``: edge-token
drop 1/3, End, Pad to 51, per-part Mask with keep 0.4) and minimises the summed
per-part cross-entropy. AdamW lr 1e-4, betas (0.5, 0.9), weight decay 1e-6, MultiStepLR
(official: 300 000 steps, milestone 150 000, gamma 0.05, batch 128, no warm-up).

Validation (before training and every ``val_every`` steps, on the val split):
teacher-forced loss and token accuracy, and greedy KV-cached sampling of up to
``val_samples`` val captions, scored by token accuracy against the reference codes and
by the length error in tokens. ``best/`` holds the checkpoint with the lowest
``select`` metric (default ``val_loss``); ``last/`` the latest. Both are complete
generation checkpoints (VQ-VAE + transformer + statistics + text encoder spec).
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from parco.contract import atomic_write_bytes
from parco.train import loop
from parco.train.ckpt import load_bundle, save_bundle
from parco.train.run_io import RunDir
from parco.data.layout import dataset_fps
from parco.train.source import load_split
from parco.train.t2m_data import (Vocab, item_picker, make_batch, mask_inputs, self_feed, t2m_loss,
                                  token_accuracy)
from parco.train.tokenize import load_tokens, tokens_path


@dataclass(frozen=True)
class T2MTrainConfig:
    data: str
    vq: str
    tokens: str
    out: str
    preset: str = "paper"
    text_encoder: str = "minilm"   # "minilm" (384 + 6 side values) or "clip" (512, local dir)
    side: bool | str = "slots"     # left/right conditioning (parco.text): False, True (6 values) or "slots"
    phases: int = 0                # phase slots (parco.text): the first K temporal phases embedded apart
    bilateral: bool = False        # side slots also take two-sided clauses ("raises both arms"; parco.text)
    text_cache: str | None = None  # per-caption condition cache (default OUT/text_features.pt)
    clip_dir: str | None = None
    fuse: bool = True              # coordination on/off (ablation)
    init: str | None = None        # start from this checkpoint's transformer weights (fine-tuning; fresh optimiser)
    cond_drop: float = 0.0         # classifier-free guidance training: P(condition -> null condition) per sample
    sample_weight: str = "uniform"  # batch items: "uniform" (official) or "tokens" (P ~ code count; t2m_data)
    batch: int = 128
    lr: float = 1e-4
    iters: int = 300_000
    milestones: tuple[int, ...] = (150_000,)
    gamma: float = 0.05
    pkeep: float = 0.4
    self_feed: float = 0.0         # scheduled sampling: P(a kept input code -> the model's own draw) (t2m_data)
    self_feed_top_k: int = 5       # that draw among the model's top-k codes (0: all codes)
    drop_p: float = 1 / 3
    seed: int = 123
    val_every: int = 10_000
    log_every: int = 100
    val_samples: int = 256
    select: str = "val_loss"       # or "val_greedy_err" (1 - greedy token accuracy)
    overrides: tuple[str, ...] = ()  # "key=value" model-config fields on top of the preset
    device: str = "auto"
    threads: int | None = None  # torch CPU threads (1 is fastest on a shared, oversubscribed CPU)
    amp: bool = True
    cpu_amp: bool = False      # bf16 autocast on CPU too (loop.autocast; ~2x on CPUs with native bf16)
    progress: bool = True


@dataclass
class Items:
    codes: list[np.ndarray]    # (P, L) per item
    captions: list[list[int]]  # caption ids (rows of the feature table) per item


def build_items(token_file: Path, data: str, split: str, captions: dict[str, int]) -> Items:
    tokens = load_tokens(token_file)
    ds = load_split(data, split)
    rate_fps = ds.fps / 4
    items = Items([], [])
    for clip in ds.clips:
        codes = tokens.get(clip.name)
        if codes is None or codes.shape[1] == 0:
            continue
        whole = []
        for cap in clip.captions:
            cid = captions.setdefault(cap.caption, len(captions))
            if cap.whole_clip:
                whole.append(cid)
                continue
            piece = codes[:, int(cap.start * rate_fps):int(cap.end * rate_fps)]
            if piece.shape[1] > 0:
                items.codes.append(piece)
                items.captions.append([cid])
        if whole:
            items.codes.append(codes)
            items.captions.append(whole)
    return items


def encode_captions(texts: list[str], encoder, cache: Path, batch: int = 256, progress: bool = False) -> torch.Tensor:
    """(N, dim) condition table for ``texts``; vectors are cached per text in ``cache`` (keyed by the
    encoder spec), so reruns, resumes and ablations encode only captions not seen before."""
    known: dict[str, torch.Tensor] = {}
    cache = Path(cache)
    if cache.is_file():
        data = torch.load(cache, map_location="cpu", weights_only=True)
        if data.get("spec") == repr(encoder.spec):
            known = dict(zip(data["texts"], data["features"]))
    missing = sorted((t for t in dict.fromkeys(texts) if t not in known), key=len)  # less padding per batch
    if missing:
        bar = loop.progress(len(missing), 0, progress, "encode captions")
        for i in range(0, len(missing), batch):
            chunk = missing[i:i + batch]
            known.update(zip(chunk, encoder.encode(chunk).float()))
            bar.update(len(chunk))
        bar.close()
        cache.parent.mkdir(parents=True, exist_ok=True)
        names = list(known)
        buf = io.BytesIO()
        torch.save({"spec": repr(encoder.spec), "texts": names, "features": torch.stack([known[t] for t in names])},
                   buf)
        atomic_write_bytes(cache, lambda f: f.write(buf.getvalue()))
    return torch.stack([known[t] for t in texts]) if texts else torch.zeros(0, encoder.dim)


def greedy_tokens(model, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy sampling -> (tokens (B, P, L), lengths (B,)) with the project's sampler."""
    from parco.sampling import sample

    res = sample(model, cond, greedy=True)
    return res.tokens, res.lengths


@torch.no_grad()
def validate(model, items: Items, feats: torch.Tensor, vocab: Vocab, cfg: T2MTrainConfig, device) -> dict[str, float]:
    was = model.training
    model.eval()
    block = model.cfg.block_size
    rng = np.random.default_rng([cfg.seed, 4242])
    loss_sum = acc_sum = 0.0
    n = 0
    for i in range(0, len(items.codes), 256):
        codes = items.codes[i:i + 256]
        cond = feats[[c[0] for c in items.captions[i:i + 256]]].to(device)
        inp, tgt = make_batch(codes, rng, vocab, block_size=block, drop_p=0.0, pkeep=1.0, trim=True)
        logits = model(inp.to(device), cond)
        loss, _ = t2m_loss(logits, tgt.to(device), vocab.pad)
        loss_sum += float(loss) * len(codes)
        acc_sum += token_accuracy(logits, tgt.to(device), vocab.pad) * len(codes)
        n += len(codes)
    out = {"val_loss": loss_sum / n, "val_acc": acc_sum / n}
    k = min(cfg.val_samples, len(items.codes))
    if k:
        cond = feats[[c[0] for c in items.captions[:k]]].to(device)
        toks, lens = greedy_tokens(model, cond)
        hits = total = 0
        len_err = 0.0
        for j in range(k):
            ref = torch.as_tensor(items.codes[j][:, :block - 1])
            m = min(int(lens[j]), ref.shape[1])
            hits += int((toks[j, :, :m].cpu() == ref[:, :m]).sum())
            total += ref.numel()
            len_err += abs(int(lens[j]) - ref.shape[1])
        out |= {"val_greedy_acc": hits / max(total, 1), "val_greedy_err": 1 - hits / max(total, 1),
                "val_len_err": len_err / k}
    model.train(was)
    return out


@torch.no_grad()
def fed_inputs(model, inp: torch.Tensor, cond: torch.Tensor, rng, vocab: Vocab, cfg: T2MTrainConfig,
               device) -> np.ndarray:
    """``cfg.self_feed`` of the clean input's codes replaced by the model's own draws (t2m_data.self_feed),
    from one pass in eval mode (no dropout) under the run's precision."""
    was = model.training
    model.eval()
    with loop.autocast(device, cfg.amp, cpu=cfg.cpu_amp):
        logits = model(inp.to(device), cond.to(device))
    model.train(was)
    return self_feed(inp.numpy(), logits, rng, vocab, cfg.self_feed, cfg.self_feed_top_k)


def init_transformer(path: str, model, spec: dict) -> None:
    """Copy the transformer weights of checkpoint ``path`` into ``model`` (same config, strict).

    One widening is allowed: a source trained without phase slots (text spec otherwise equal) has a
    condition that is a prefix of the new one, so its condition projections are copied into the first
    columns and the new columns start at zero: the fine-tune starts from the source's exact outputs. (A
    source with K > 0 slots is no prefix: its last slot averages the later phases.) ``bilateral`` may
    differ: it changes what the side slots hold, not where the condition's values are; so may ``dropout``.
    A model with more layers (``n_layers``) starts from a source with fewer: the source's layers are copied and
    the new ones appended as the identity (``parco.transformer.deepened_state``), so the fine-tune starts from
    the source's outputs (to the LayerNorm eps)."""
    from dataclasses import replace

    from parco.errors import ContractError
    from parco.text import side_dim
    from parco.transformer import deepened_state

    source = load_bundle(path, need_transformer=True)
    src_spec, state = dict(source.text_encoder or {}), source.transformer.state_dict()
    if src_spec.get("side") == "slots" and spec.get("side") == "slots":  # same layout either way
        src_spec = {k: v for k, v in src_spec.items() if k != "bilateral"} | \
            ({"bilateral": True} if spec.get("bilateral") else {})
    source_cfg = replace(source.transformer.cfg, dropout=model.cfg.dropout)   # dropout holds no weights
    if source_cfg.n_layers < model.cfg.n_layers:   # deepening: the new layers start as the identity
        state = deepened_state(model, state, source_cfg.n_layers)
        source_cfg = replace(source_cfg, n_layers=model.cfg.n_layers)
    width, phases = source_cfg.cond_dim, spec.get("phases", 0)
    if (phases and src_spec == {k: v for k, v in spec.items() if k != "phases"}
            and source_cfg == replace(model.cfg, cond_dim=width)):
        base = (model.cfg.cond_dim - width) // phases  # the sentence embedding's size
        if side_dim(spec.get("side"), base) != width:
            raise ContractError(path, "--init checkpoint's condition is not a prefix of the new one")
        for name, w in model.state_dict().items():
            if name.endswith("cond_emb.weight"):
                state[name] = torch.cat([state[name], w.new_zeros(w.shape[0], w.shape[1] - width)], dim=1)
    elif src_spec != spec:
        raise ContractError(path, f"--init checkpoint's text encoder is {source.text_encoder}, this run's {spec}; "
                                  "pass its --text-encoder/--side/--phases (or --phases K from a checkpoint without "
                                  "phase slots; --bilateral may differ)")
    elif source_cfg != model.cfg:
        diff = sorted(k for k, v in vars(model.cfg).items() if getattr(source_cfg, k, None) != v)
        raise ContractError(path, f"--init checkpoint's transformer config differs in {', '.join(diff)}; "
                                  "pass the same --preset/--set values it was trained with")
    model.load_state_dict(state)


def train_t2m(cfg: T2MTrainConfig, *, resume: bool = False) -> Path:
    from parco.config import TransformerConfig
    from parco.text import build_text_encoder
    from parco.transformer import ParCoTransformer

    dist = loop.Dist.setup(cfg.device, cfg.threads)
    if dist.is_main:
        loop.warn_cpu_amp(dist.device, cfg.cpu_amp)
    run = RunDir(cfg.out, "t2m", cfg, is_main=dist.is_main)
    bundle = load_bundle(cfg.vq, with_transformer=False)
    encoder = build_text_encoder({"kind": cfg.text_encoder, "side": cfg.side, "phases": cfg.phases,
                                  "bilateral": cfg.bilateral}, clip_dir=cfg.clip_dir)
    spec = encoder.spec
    captions: dict[str, int] = {}
    train = build_items(tokens_path(cfg.tokens, "train"), cfg.data, "train", captions)
    val = build_items(tokens_path(cfg.tokens, "val"), cfg.data, "val", captions)
    feats = encode_captions(list(captions), encoder, Path(cfg.text_cache or run.path / "text_features.pt"),
                            progress=cfg.progress and dist.is_main)
    t_cfg = TransformerConfig.preset(cfg.preset, **(loop.parse_overrides(cfg.overrides) | {
        "codebook_size": bundle.vqvae.cfg.codebook_size, "cond_dim": encoder.dim, "fuse": cfg.fuse,
        "parts": bundle.vqvae.cfg.parts}))
    vocab = Vocab(t_cfg.codebook_size)
    torch.manual_seed(cfg.seed)
    model = ParCoTransformer(t_cfg).to(dist.device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(0.5, 0.9), weight_decay=1e-6)
    state = loop.RunState()
    if resume and run.has_state():
        state = run.resume(model, opt)
    elif cfg.init:
        init_transformer(cfg.init, model, spec)
    net = dist.wrap(model)
    meta = {"dataset": bundle.dataset, "vq_checkpoint": str(cfg.vq), "fps": dataset_fps(bundle.dataset),
            "train_items": len(train.codes), "val_items": len(val.codes), "captions": len(captions),
            "cond_drop": cfg.cond_drop, "init": cfg.init}

    def evaluate_and_save() -> None:
        if dist.is_main:
            metrics = validate(model, val, feats, vocab, cfg, dist.device)
            improved = metrics[cfg.select] < state.best
            if improved:
                state.best, state.best_step = metrics[cfg.select], state.step
            for name in (("best", "last") if improved else ("last",)):
                save_bundle(run.path / name, vq=bundle.vqvae, mean=bundle.mean, std=bundle.std, transformer=model,
                            text_encoder=spec, meta=meta | {"step": state.step, **metrics})
            run.log_val({"step": state.step} | metrics | {"best": int(improved)})
            run.save_state(state, opt, model)
        dist.barrier()

    if state.step == 0:
        evaluate_and_save()
    pick_items = item_picker([c.shape[1] for c in train.codes], cfg.sample_weight)
    bar = loop.progress(cfg.iters, state.step, cfg.progress and dist.is_main, "train t2m")
    net.train()
    while state.step < cfg.iters:
        step = state.step
        rng = loop.step_rng(cfg.seed, dist.rank, step)
        pick = pick_items(rng, cfg.batch)
        cap = [train.captions[i][int(rng.integers(0, len(train.captions[i])))] for i in pick]
        inp, tgt = make_batch([train.codes[i] for i in pick], rng, vocab, block_size=t_cfg.block_size,
                              drop_p=cfg.drop_p, pkeep=1.0 if cfg.self_feed > 0 else cfg.pkeep, trim=True)
        cond = feats[cap]
        if cfg.cond_drop > 0:  # drawn after the batch, so a run without it keeps its batches
            cond = cond.masked_fill(torch.from_numpy(rng.random(cfg.batch) < cfg.cond_drop)[:, None], 0.0)
        if cfg.self_feed > 0:  # the model's own draws on the clean input, then the Mask corruption
            inp = torch.from_numpy(mask_inputs(fed_inputs(model, inp, cond, rng, vocab, cfg, dist.device),
                                               rng, vocab, cfg.pkeep))
        lr = loop.lr_at(step, cfg.lr, milestones=cfg.milestones, gamma=cfg.gamma)
        loop.set_lr(opt, lr)
        with loop.autocast(dist.device, cfg.amp, cpu=cfg.cpu_amp):
            logits = net(inp.to(dist.device), cond.to(dist.device))
        loss, per_part = t2m_loss(logits, tgt.to(dist.device), vocab.pad)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        state.step += 1
        bar.update(1)
        if dist.is_main and (state.step % cfg.log_every == 0 or state.step == cfg.iters):
            row = {"step": state.step, "lr": lr, "loss": loss.item(),
                   "acc": token_accuracy(logits.detach(), tgt.to(dist.device), vocab.pad)}
            row |= {f"loss/{p}": float(v) for p, v in zip(t_cfg.part_names, per_part.detach())}
            run.log_train(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}")
        if state.step % cfg.val_every == 0 or state.step == cfg.iters:
            evaluate_and_save()
    bar.close()
    dist.close()
    return run.path
