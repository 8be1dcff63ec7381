"""Official ParCo checkpoints -> native checkpoint directory (``parco convert-official``).

Reads the official ``net_*.pth`` files with ``torch.load(weights_only=True)`` (no code
runs): the VQ-VAE file holds ``{'net': state_dict}`` (402 keys ``vqvae.{enc,dec}_P.*``,
``vqvae.quantizer_P.codebook``), the transformer file ``{'trans': state_dict}`` (2094
flat keys ``{P}_*``; reference §8). The native configs are inferred from the tensor
shapes (dataset from the leg input width 50/62; width, layers, codebook, condition size,
block size, coordination on/off); the head count is not visible in any shape and is a
parameter (official 16).

Validation is strict: the expected official key set and every shape are generated from
the inferred native model, and *all* missing keys, unexpected keys and wrong shapes are
collected into one :class:`ConvertError` (attributes ``missing``, ``unexpected``,
``mismatched``, ``other``) whose one-line message lists them (the first 12 of each kind). The deterministic
tensors the official file also stores (6 sin/cos tables ``{P}_pos_embed.embed``, the
causal ``attn.mask`` buffers) are regenerated and compared, not copied.

Mapping: VQ keys are renamed only (``vqvae.enc_P.model.X`` -> ``parts.P.encoder.model.X``,
``dec`` -> ``decoder``, ``quantizer_P.codebook`` -> ``parts.P.quantizer.codebook``).
Transformer keys ``{P}_X`` go to the part's module ``parts.{P}.X'``; the separate
``attn.query/key/value`` become ``attn.qkv`` stacked q, k, v (the checkpoint stores them
in key, query, value order, so order is taken from the names); ``mlp.0/2`` ->
``mlp.fc/proj``; ``ln_i`` / ``fuse_i.mlp.{0,2,4}`` -> ``coord.i.ln`` / ``coord.i.fuse.{0,1,2}``
(the column blocks of ``fuse.mlp.0`` already follow the canonical "other parts" order).
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
import torch

from parco.config import TransformerConfig, VQConfig, part_names
from parco.errors import ParcoError
from parco.transformer import ParCoTransformer, sincos_table
from parco.vqvae import ParCoVQVAE

_DATASET_BY_LEG_DIM = {50: "humanml3d", 62: "kit"}
CLIP_SPEC = {"kind": "clip", "side": False}  # the official condition: CLIP ViT-B/32, 512-d


class ConvertError(ParcoError):
    """An official checkpoint does not have the expected keys or shapes (all problems listed)."""

    def __init__(self, what: str, missing=(), unexpected=(), mismatched=(), other=()):
        self.missing, self.unexpected = sorted(missing), sorted(unexpected)
        self.mismatched, self.other = list(mismatched), list(other)
        lines = []

        def listing(title, items, fmt=str):
            if items:
                shown = [fmt(i) for i in items[:12]]
                more = f" ... and {len(items) - 12} more" if len(items) > 12 else ""
                lines.append(f"{title} ({len(items)}): " + ", ".join(shown) + more)

        listing("missing keys", self.missing)
        listing("unexpected keys", self.unexpected)
        listing("wrong shapes", self.mismatched, lambda m: f"{m[0]} expected {list(m[1])} got {list(m[2])}")
        listing("other problems", self.other)
        lines.append("check that the file is an official ParCo checkpoint of the expected kind "
                     "(--vq: net_*.pth of the VQ-VAE run, --trans: net_*.pth of the Trans run)")
        super().__init__(f"{what}: the state dict does not match the official ParCo layout: " + "; ".join(lines))


# ----- VQ-VAE ---------------------------------------------------------------------------
def vq_native_to_official(key: str) -> str:
    m = re.fullmatch(r"parts\.([A-Za-z_]+)\.(encoder|decoder|quantizer)\.(.*)", key)
    if m is None:
        raise KeyError(key)
    part, kind, rest = m.groups()
    prefix = {"encoder": "enc", "decoder": "dec", "quantizer": "quantizer"}[kind]
    return f"vqvae.{prefix}_{part}.{rest}"


def infer_vq_config(sd: dict[str, torch.Tensor]) -> tuple[VQConfig, str]:
    """(VQConfig, dataset) from the shapes of an official VQ-VAE state dict."""
    parts = "uplow" if "vqvae.enc_Upper.model.0.weight" in sd else "six"
    names = part_names(parts)
    try:
        book = sd[f"vqvae.quantizer_{names[-1]}.codebook"]
        kw = {"parts": parts, "codebook_size": int(book.shape[0]), "code_dim": int(book.shape[1]),
              "width": int(sd[f"vqvae.enc_{names[-1]}.model.0.weight"].shape[0])}
        if parts == "six":
            kw["root_code_dim"] = int(sd["vqvae.quantizer_Root.codebook"].shape[1])
            kw["root_width"] = int(sd["vqvae.enc_Root.model.0.weight"].shape[0])
            leg = int(sd["vqvae.enc_R_Leg.model.0.weight"].shape[1])
            dataset = _DATASET_BY_LEG_DIM.get(leg)
            if dataset is None:
                raise ConvertError("VQ-VAE", other=[f"R_Leg input width {leg} is neither 50 (HumanML3D) nor 62 (KIT)"])
        else:
            dataset = "humanml3d"
    except KeyError as exc:
        raise ConvertError("VQ-VAE", missing=[exc.args[0]]) from None
    return VQConfig(**kw), dataset


def convert_vq(sd: dict[str, torch.Tensor]) -> ParCoVQVAE:
    cfg, dataset = infer_vq_config(sd)
    model = ParCoVQVAE(cfg, dataset)
    expected = {vq_native_to_official(k): (k, v) for k, v in model.state_dict().items()}
    _check("VQ-VAE", sd, {k: tuple(v.shape) for k, (_, v) in expected.items()})
    model.load_state_dict({native: sd[off] for off, (native, _) in expected.items()}, strict=True)
    return model.eval()


# ----- transformer ----------------------------------------------------------------------
def transformer_rules(cfg: TransformerConfig) -> list[tuple[str, list[str]]]:
    """(native key, official keys) pairs with ``{P}`` standing for the part name in both; the
    native tensor of part P is ``cat_j(official[template_j(P)])`` along dim 0."""
    rules = [("tok_emb.weight", ["{P}_tok_emb.weight"]),
             ("cond_emb.weight", ["{P}_cond_emb.weight"]), ("cond_emb.bias", ["{P}_cond_emb.bias"])]
    for i in range(cfg.n_layers):
        b = f"{{P}}_block_{i}"
        for w in ("weight", "bias"):
            rules += [(f"blocks.{i}.ln1.{w}", [f"{b}.ln1.{w}"]), (f"blocks.{i}.ln2.{w}", [f"{b}.ln2.{w}"]),
                      (f"blocks.{i}.attn.qkv.{w}", [f"{b}.attn.query.{w}", f"{b}.attn.key.{w}", f"{b}.attn.value.{w}"]),
                      (f"blocks.{i}.attn.proj.{w}", [f"{b}.attn.proj.{w}"]),
                      (f"blocks.{i}.mlp.fc.{w}", [f"{b}.mlp.0.{w}"]), (f"blocks.{i}.mlp.proj.{w}", [f"{b}.mlp.2.{w}"])]
    if cfg.fuse:
        for i in range(1, cfg.n_layers):
            for w in ("weight", "bias"):
                rules.append((f"coord.{i}.ln.{w}", [f"{{P}}_ln_{i}.{w}"]))
                rules += [(f"coord.{i}.fuse.{j}.{w}", [f"{{P}}_fuse_{i}.mlp.{2 * j}.{w}"]) for j in range(3)]
    rules += [("ln_f.weight", ["{P}_ln_f.weight"]), ("ln_f.bias", ["{P}_ln_f.bias"]), ("head.weight", ["{P}_head.weight"])]
    return [("parts.{P}." + native, templates) for native, templates in rules]


def _fixed_keys(cfg: TransformerConfig) -> dict[str, tuple[int, ...]]:
    out = {}
    for p in cfg.part_names:
        out[f"{p}_pos_embed.embed"] = (cfg.block_size, 1, cfg.d_model)
        for i in range(cfg.n_layers):
            out[f"{p}_block_{i}.attn.mask"] = (1, 1, cfg.block_size, cfg.block_size)
    return out


def official_transformer_shapes(cfg: TransformerConfig) -> dict[str, tuple[int, ...]]:
    """Every key of the official transformer state dict for ``cfg`` with its shape."""
    with torch.device("meta"):
        native = ParCoTransformer(cfg).state_dict()
    shapes = _fixed_keys(cfg)
    for key, templates in transformer_rules(cfg):
        for p in cfg.part_names:
            shape = list(native[key.replace("{P}", p)].shape)
            shape[0] //= len(templates)
            for t in templates:
                shapes[t.replace("{P}", p)] = tuple(shape)
    return shapes


def infer_transformer_config(sd: dict[str, torch.Tensor], n_heads: int = 16) -> TransformerConfig:
    parts = "uplow" if "Upper_tok_emb.weight" in sd else "six"
    p0 = part_names(parts)[0]
    try:
        vocab, d = sd[f"{p0}_tok_emb.weight"].shape
        n_layers = sum(1 for k in sd if re.fullmatch(rf"{p0}_block_\d+\.ln1\.weight", k))
        return TransformerConfig(
            parts=parts, codebook_size=int(vocab) - 3, d_model=int(d), n_layers=n_layers, n_heads=n_heads,
            block_size=int(sd[f"{p0}_pos_embed.embed"].shape[0]),
            ff_mult=int(sd[f"{p0}_block_0.mlp.0.weight"].shape[0]) // int(d),
            cond_dim=int(sd[f"{p0}_cond_emb.weight"].shape[1]), fuse=f"{p0}_ln_1.weight" in sd)
    except KeyError as exc:
        raise ConvertError("transformer", missing=[exc.args[0]]) from None


def convert_transformer(sd: dict[str, torch.Tensor], n_heads: int = 16) -> ParCoTransformer:
    cfg = infer_transformer_config(sd, n_heads)
    _check("transformer", sd, official_transformer_shapes(cfg))
    other = []
    table = sincos_table(cfg.block_size, cfg.d_model)
    causal = torch.ones(cfg.block_size, cfg.block_size).tril()
    for key in _fixed_keys(cfg):
        t = sd[key].float()
        ref = table[:, None, :] if key.endswith("pos_embed.embed") else causal[None, None]
        if not torch.allclose(t, ref, atol=1e-5):
            other.append(f"{key} differs from the regenerated table (max |diff| {float((t - ref).abs().max()):.3g})")
    if other:
        raise ConvertError("transformer", other=other)
    state = {key.replace("{P}", p): torch.cat([sd[t.replace("{P}", p)] for t in templates], 0)
             for key, templates in transformer_rules(cfg) for p in cfg.part_names}
    model = ParCoTransformer(cfg)
    model.load_state_dict(state, strict=True)
    return model.eval()


def _check(what: str, sd: dict, expected: dict[str, tuple[int, ...]]) -> None:
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    mismatched = [(k, expected[k], tuple(sd[k].shape)) for k in expected if k in sd and tuple(sd[k].shape) != expected[k]]
    if missing or unexpected or mismatched:
        raise ConvertError(what, missing, unexpected, mismatched)


# ----- files and CLI -------------------------------------------------------------------
def load_official(path: str | Path, key: str) -> dict[str, torch.Tensor]:
    """``torch.load(weights_only=True)`` an official .pth and unwrap ``{key: state_dict}``."""
    path = Path(path)
    if not path.is_file():
        raise ParcoError(f"{path}: no such file; expected an official ParCo checkpoint (.pth)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for foreign/corrupt files
        raise ParcoError(f"{path}: cannot be read as a weights-only torch file ({type(exc).__name__}: {exc})") from None
    if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
        return dict(obj[key])
    keys = list(obj)[:5] if isinstance(obj, dict) else type(obj).__name__
    raise ParcoError(f"{path}: expected a dict with key {key!r} (official format), got {keys}")


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Convert official ParCo checkpoints to a native checkpoint.")
    ap.add_argument("--vq", required=True, help="official VQ-VAE net_last.pth ({'net': state_dict})")
    ap.add_argument("--trans", required=True, help="official transformer net_best_fid.pth ({'trans': state_dict})")
    ap.add_argument("--out", required=True, help="output checkpoint directory")
    ap.add_argument("--mean", help="mean.npy of the normalisation (official: the evaluator's meta/mean.npy)")
    ap.add_argument("--std", help="std.npy of the normalisation (official: the evaluator's meta/std.npy)")
    ap.add_argument("--heads", type=int, default=16, help="attention heads (not stored in the file; official 16)")
    return ap


def main(args) -> int:
    from parco.checkpoint import Checkpoint, save_checkpoint

    vq = convert_vq(load_official(args.vq, "net"))
    trans = convert_transformer(load_official(args.trans, "trans"), args.heads)
    if trans.cfg.codebook_size != vq.cfg.codebook_size or trans.cfg.parts != vq.cfg.parts:
        raise ConvertError("pair", other=[f"VQ-VAE ({vq.cfg.parts}, K={vq.cfg.codebook_size}) and transformer "
                                          f"({trans.cfg.parts}, K={trans.cfg.codebook_size}) do not belong together"])
    mean = std = None
    if (args.mean is None) != (args.std is None):
        raise ParcoError("give --mean and --std together")
    if args.mean is not None:
        mean, std = (np.load(p, allow_pickle=False).astype(np.float32).reshape(-1) for p in (args.mean, args.std))
    from parco.text import spec_dim

    clip_dim = spec_dim(CLIP_SPEC)
    clip = trans.cfg.cond_dim == clip_dim   # else no CLIP model builds its condition
    save_checkpoint(args.out, Checkpoint(dataset=vq.dataset, vqvae=vq, transformer=trans, mean=mean, std=std,
                                         text_encoder=dict(CLIP_SPEC) if clip else {"kind": "precomputed"},
                                         extra={"source": "official ParCo", "vq": str(args.vq), "trans": str(args.trans)}))
    counts = trans.parameter_counts()
    print(f"wrote {args.out}: dataset {vq.dataset}, transformer {counts['total']:,} values, "
          f"VQ-VAE {vq.parameter_counts()['learnable']:,} learnable"
          + ("" if mean is not None else "; no --mean/--std given: the checkpoint has no normalisation statistics")
          + ("" if clip else f"; its condition is {trans.cfg.cond_dim} values, not CLIP's {clip_dim}: "
                             "generate with --text-feature FEAT.npy"))
    return 0


__all__ = ["convert_vq", "convert_transformer", "ConvertError", "official_transformer_shapes",
           "infer_transformer_config", "infer_vq_config", "load_official", "build_parser", "main"]
