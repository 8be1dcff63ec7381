"""Model checkpoints: a directory of safetensors files plus ``config.json``; never pickled.

Layout (schema ``ParcoCheckpoint/2``)::

    DIR/config.json              schema, dataset, text_encoder, cond_dim, vq_config,
                                 transformer_config (the dicts that built the models,
                                 or null), files present, extra (JSON metadata)
    DIR/vqvae.safetensors        ParCoVQVAE state dict (includes the codebook buffers)
    DIR/transformer.safetensors  ParCoTransformer state dict
    DIR/stats.safetensors        mean, std (D,) float32: the normalisation statistics
    DIR/extra.safetensors        optional caller tensors (e.g. the arms' mirror table, ``parco.mirror``)

A model's weights may be stored as float16 (``save_checkpoint(..., half=("transformer",))``, listed
under ``"half"`` in config.json); they load into the float32 model (``load_state_dict`` casts).

Any of the models may be absent (a stage-1 run saves only the VQ-VAE). Every file is
written atomically (temp file + rename); ``config.json`` is written last, so a directory
without it is incomplete. Loading rebuilds each model from its stored config and loads
the weights with ``strict=True``; safetensors cannot execute code.

Versions: ``/2`` stores the transformer per part (``parts.{part}.*``, the module layout
of ``parco.transformer``). ``/1`` (written until 2026-12-12) stored every transformer
weight once with a leading part axis in canonical part order (``tok_emb`` (P, V, d),
``blocks.i.attn.qkv.weight`` (P, 3d, d), ...). A ``/1`` directory still loads: its
transformer state is migrated key by key (:func:`migrate_transformer_v1`: v1 key
``K`` slice ``p`` -> ``parts.{part_p}.K``, ``tok_emb`` -> ``tok_emb.weight``), with the
same strict key and shape check. The VQ-VAE layout is the same in both versions.
Saving always writes ``/2``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from parco.config import TransformerConfig, VQConfig
from parco.contract import atomic_write_bytes, load_json, save_json
from parco.errors import ContractError
from parco.transformer import ParCoTransformer
from parco.vqvae import ParCoVQVAE

SCHEMA = "ParcoCheckpoint/2"
SCHEMA_V1 = "ParcoCheckpoint/1"  # stacked transformer layout; read through migrate_transformer_v1


@dataclass
class Checkpoint:
    dataset: str
    vqvae: ParCoVQVAE | None = None
    transformer: ParCoTransformer | None = None
    mean: np.ndarray | None = None       # (D,) float32, feature mean
    std: np.ndarray | None = None        # (D,) float32, feature std
    text_encoder: dict | None = None     # spec of the text encoder (parco.text.build_text_encoder), JSON
    extra: dict[str, Any] = field(default_factory=dict)
    extra_tensors: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def cond_dim(self) -> int | None:
        return self.transformer.cfg.cond_dim if self.transformer is not None else None


def _write_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    data = st_save({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()})
    atomic_write_bytes(path, lambda f: f.write(data))


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ContractError(path, "missing; the checkpoint's config.json lists it")
    try:
        return st_load(path.read_bytes())
    except Exception as exc:  # noqa: BLE001 - safetensors raises several types for corrupt files
        raise ContractError(path, f"not a readable safetensors file ({type(exc).__name__}: {exc})") from None


def _half_state(state: dict[str, torch.Tensor], where: Path) -> dict[str, torch.Tensor]:
    """Floating tensors of ``state`` rounded to float16 (others as they are); a value float16 cannot hold is refused."""
    out = {k: v.detach().to(torch.float16) if v.is_floating_point() else v for k, v in state.items()}
    bad = [k for k, v in out.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ContractError(where, f"{len(bad)} tensors overflow float16 (first: {bad[0]}); store them as float32")
    return out


def save_checkpoint(directory: str | Path, ckpt: Checkpoint, *, half: tuple[str, ...] = ()) -> Path:
    """Write ``ckpt`` into ``directory`` (created if needed); returns the directory.

    ``half`` names models (``"vqvae"``, ``"transformer"``) whose floating weights are stored as float16: half
    the bytes (the embedded model's size limit). ``config.json`` lists them under ``"half"``; loading casts
    them back into the float32 models, so a loaded model computes in float32 with float16-rounded weights."""
    directory = Path(directory)
    if not set(half) <= {"vqvae", "transformer"}:
        raise ValueError(f"half must name 'vqvae' and/or 'transformer', got {half}")
    halved = sorted(m for m in half if getattr(ckpt, m) is not None)   # what is stored as float16
    stored = lambda name, state: _half_state(state, directory) if name in halved else state  # noqa: E731
    directory.mkdir(parents=True, exist_ok=True)
    files = []
    if ckpt.vqvae is not None:
        if ckpt.vqvae.dataset != ckpt.dataset:
            raise ContractError(directory, f"VQ-VAE built for {ckpt.vqvae.dataset!r}, checkpoint says {ckpt.dataset!r}")
        _write_tensors(directory / "vqvae.safetensors", stored("vqvae", ckpt.vqvae.state_dict()))
        files.append("vqvae.safetensors")
    if ckpt.transformer is not None:
        _write_tensors(directory / "transformer.safetensors", stored("transformer", ckpt.transformer.state_dict()))
        files.append("transformer.safetensors")
    if (ckpt.mean is None) != (ckpt.std is None):
        raise ContractError(directory, "mean and std must be given together")
    if ckpt.mean is not None:
        mean, std = np.asarray(ckpt.mean, np.float32), np.asarray(ckpt.std, np.float32)
        if mean.shape != std.shape or mean.ndim != 1:
            raise ContractError(directory, f"mean/std must be equal 1-D shapes, got {mean.shape} and {std.shape}")
        _write_tensors(directory / "stats.safetensors", {"mean": torch.from_numpy(mean), "std": torch.from_numpy(std)})
        files.append("stats.safetensors")
    if ckpt.extra_tensors:
        _write_tensors(directory / "extra.safetensors", ckpt.extra_tensors)
        files.append("extra.safetensors")
    save_json(directory / "config.json", {
        "schema": SCHEMA,
        "dataset": ckpt.dataset,
        "text_encoder": ckpt.text_encoder,
        "cond_dim": ckpt.cond_dim,
        "vq_config": ckpt.vqvae.cfg.to_dict() if ckpt.vqvae is not None else None,
        "transformer_config": ckpt.transformer.cfg.to_dict() if ckpt.transformer is not None else None,
        "files": files,
        **({"half": halved} if halved else {}),
        "extra": json.loads(json.dumps(ckpt.extra)),  # must be plain JSON
    })
    return directory


def _v1_key(native: str) -> tuple[str, str]:
    """``parts.{part}.{rest}`` (v2) -> (part, v1 key of the stacked tensor)."""
    _, part, rest = native.split(".", 2)
    return part, "tok_emb" if rest == "tok_emb.weight" else rest


def migrate_transformer_v1(state: dict[str, torch.Tensor], cfg: TransformerConfig,
                           where: str | Path = "transformer state") -> dict[str, torch.Tensor]:
    """A ``ParcoCheckpoint/1`` (stacked) transformer state dict -> the per-part ``/2`` one.

    Every v1 tensor has a leading axis of ``cfg.n_parts`` in ``cfg.part_names`` order;
    slice p becomes ``parts.{part_p}.{key}``. All missing/unexpected keys and wrong
    shapes are reported in one ``ContractError``."""
    with torch.device("meta"):
        target = ParCoTransformer(cfg).state_dict()
    order = {name: i for i, name in enumerate(cfg.part_names)}
    expected: dict[str, tuple[int, ...]] = {}
    for native, t in target.items():
        expected[_v1_key(native)[1]] = (cfg.n_parts, *t.shape)
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [f"{k} expected {list(s)} got {list(state[k].shape)}" for k, s in expected.items()
             if k in state and tuple(state[k].shape) != s]
    if missing or unexpected or wrong:
        problems = [f"{title} ({len(items)}): {', '.join(items[:8])}" + (" ..." if len(items) > 8 else "")
                    for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                                         ("wrong shapes", wrong)) if items]
        raise ContractError(where, f"not a {SCHEMA_V1} transformer of the stored config: " + "; ".join(problems))
    out = {}
    for native in target:
        part, key = _v1_key(native)
        out[native] = state[key][order[part]].clone()
    return out


def _load_state(model: torch.nn.Module, path: Path, migrate=None) -> None:
    tensors = _read_tensors(path)
    if migrate is not None:
        tensors = migrate(tensors, path)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise ContractError(path, f"weights do not match the stored config: {exc}") from None


def _read_meta(path: Path) -> dict:
    try:
        return load_json(path, SCHEMA)
    except ContractError as exc:
        try:
            return load_json(path, SCHEMA_V1)
        except ContractError:
            raise ContractError(path, f"{str(exc)[len(exc.path) + 2:]} (or the older {SCHEMA_V1!r})") from None


def _check_text_spec(ckpt: Checkpoint, where: Path) -> None:
    """The stored text-encoder spec is valid and builds the condition size the transformer takes."""
    from parco.text import TextEncoderError, spec_dim

    if ckpt.text_encoder is None:
        return
    try:
        dim = spec_dim(ckpt.text_encoder)
    except TextEncoderError as exc:
        raise ContractError(where, f"text_encoder {ckpt.text_encoder}: {exc}") from None
    if dim is not None and dim != ckpt.cond_dim:
        raise ContractError(where, f"text_encoder {ckpt.text_encoder} builds a {dim}-value condition, the transformer "
                                   f"takes {ckpt.cond_dim}; fix the spec or the transformer_config")


def read_extra(directory: str | Path) -> dict:
    """The ``extra`` record of the checkpoint in ``directory`` (its config.json only: no weights are read), e.g. the
    recommended sampling that ``parco run`` checks its flags against before any work."""
    return _read_meta(Path(directory) / "config.json").get("extra") or {}


def stored_half(directory: str | Path) -> tuple[str, ...]:
    """The models the checkpoint in ``directory`` stores as float16 (config.json ``"half"``), for saving it again
    the same way (``save_checkpoint(..., half=...)``)."""
    return tuple(_read_meta(Path(directory) / "config.json").get("half") or ())


def load_checkpoint(directory: str | Path, *, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Rebuild the models stored in ``directory``; they come back in eval mode."""
    directory = Path(directory)
    meta = _read_meta(directory / "config.json")
    files = set(meta.get("files", []))
    ckpt = Checkpoint(dataset=meta["dataset"], text_encoder=meta.get("text_encoder"), extra=meta.get("extra") or {})
    if meta.get("vq_config") is not None:
        ckpt.vqvae = ParCoVQVAE(VQConfig.from_dict(meta["vq_config"]), ckpt.dataset)
        _load_state(ckpt.vqvae, directory / "vqvae.safetensors")
        ckpt.vqvae.to(map_location).eval()
    if meta.get("transformer_config") is not None:
        ckpt.transformer = ParCoTransformer(TransformerConfig.from_dict(meta["transformer_config"]))
        migrate = None
        if meta["schema"] == SCHEMA_V1:
            cfg = ckpt.transformer.cfg
            migrate = lambda state, where: migrate_transformer_v1(state, cfg, where)  # noqa: E731
        _load_state(ckpt.transformer, directory / "transformer.safetensors", migrate)
        ckpt.transformer.to(map_location).eval()
        _check_text_spec(ckpt, directory / "config.json")
    if "stats.safetensors" in files:
        stats = _read_tensors(directory / "stats.safetensors")
        ckpt.mean, ckpt.std = stats["mean"].numpy(), stats["std"].numpy()
    if "extra.safetensors" in files:
        ckpt.extra_tensors = _read_tensors(directory / "extra.safetensors")
    return ckpt


__all__ = ["Checkpoint", "save_checkpoint", "load_checkpoint", "read_extra", "stored_half", "migrate_transformer_v1",
           "SCHEMA",
           "SCHEMA_V1"]
