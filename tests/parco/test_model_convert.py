"""Official-checkpoint conversion against an independent reference.

The official state dicts are generated here from the key table of reference §8 (names
and shapes written out again, not taken from parco.convert), filled with random values,
and run through a direct re-statement of the official forward formulas (per-part
loops over the flat official keys). The converted native models must give the same
logits, greedy tokens and VQ tokens/reconstructions.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from parco.checkpoint import load_checkpoint
from parco.cli import main as cli_main
from parco.convert import ConvertError, convert_transformer, convert_vq
from parco.sampling import sample

PARTS = ["Root", "R_Leg", "L_Leg", "Backbone", "R_Arm", "L_Arm"]
H3D_DIMS = {"Root": 7, "R_Leg": 50, "L_Leg": 50, "Backbone": 60, "R_Arm": 60, "L_Arm": 60}
# A reduced transformer with the official naming (paper: d 256, 14 layers, 16 heads, cond 512, K 512).
D, LAYERS, HEADS, COND, K, BLOCK = 32, 3, 4, 24, 40, 51


def official_transformer_sd(seed: int = 0, cond: int = COND) -> dict[str, torch.Tensor]:
    """Keys and shapes of reference §8.2 (with D/LAYERS/COND/K scaled down), random values."""
    g = torch.Generator().manual_seed(seed)

    def w(*shape):
        return torch.randn(*shape, generator=g) * 0.2

    pe = torch.zeros(BLOCK, D)
    pos = torch.arange(BLOCK, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, D, 2, dtype=torch.float32) * -(math.log(10000.0) / D))
    pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * div), torch.cos(pos * div)
    fuse_in = 5 * D
    sd = {}
    for p in PARTS:
        sd[f"{p}_tok_emb.weight"] = w(K + 3, D)
        sd[f"{p}_cond_emb.weight"], sd[f"{p}_cond_emb.bias"] = w(D, cond), w(D)
        sd[f"{p}_pos_embed.embed"] = pe[:, None, :].clone()
        for i in range(LAYERS):
            b = f"{p}_block_{i}"
            for ln in ("ln1", "ln2"):
                sd[f"{b}.{ln}.weight"], sd[f"{b}.{ln}.bias"] = 1 + w(D), w(D)
            for name in ("key", "query", "value", "proj"):  # stored in this order officially
                sd[f"{b}.attn.{name}.weight"], sd[f"{b}.attn.{name}.bias"] = w(D, D), w(D)
            sd[f"{b}.attn.mask"] = torch.tril(torch.ones(BLOCK, BLOCK))[None, None]
            sd[f"{b}.mlp.0.weight"], sd[f"{b}.mlp.0.bias"] = w(4 * D, D), w(4 * D)
            sd[f"{b}.mlp.2.weight"], sd[f"{b}.mlp.2.bias"] = w(D, 4 * D), w(D)
        for i in range(1, LAYERS):
            sd[f"{p}_ln_{i}.weight"], sd[f"{p}_ln_{i}.bias"] = 1 + w(D), w(D)
            hid = (fuse_in + D) // 2
            sd[f"{p}_fuse_{i}.mlp.0.weight"], sd[f"{p}_fuse_{i}.mlp.0.bias"] = w(hid, fuse_in), w(hid)
            sd[f"{p}_fuse_{i}.mlp.2.weight"], sd[f"{p}_fuse_{i}.mlp.2.bias"] = w(D, hid), w(D)
            sd[f"{p}_fuse_{i}.mlp.4.weight"], sd[f"{p}_fuse_{i}.mlp.4.bias"] = w(D, D), w(D)
        sd[f"{p}_ln_f.weight"], sd[f"{p}_ln_f.bias"] = 1 + w(D), w(D)
        sd[f"{p}_head.weight"] = w(K + 1, D)
    return sd


def official_forward(sd, idx, cond):
    """The official TransformerFuseHiddenDim forward, restated per part on the flat keys."""
    def lin(x, name, bias=True):
        return x @ sd[f"{name}.weight"].T + (sd[f"{name}.bias"] if bias else 0)

    def ln(x, name):
        return F.layer_norm(x, (D,), sd[f"{name}.weight"], sd[f"{name}.bias"], 1e-5)

    def block(p, i, x):
        b = f"{p}_block_{i}"
        B, T, _ = x.shape
        h = ln(x, f"{b}.ln1")
        q, k, v = (lin(h, f"{b}.attn.{n}").view(B, T, HEADS, -1).transpose(1, 2) for n in ("query", "key", "value"))
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.shape[-1]))
        att = att.masked_fill(sd[f"{b}.attn.mask"][:, :, :T, :T] == 0, float("-inf")).softmax(-1)
        x = x + lin((att @ v).transpose(1, 2).reshape(B, T, D), f"{b}.attn.proj")
        return x + lin(F.gelu(lin(ln(x, f"{b}.ln2"), f"{b}.mlp.0")), f"{b}.mlp.2")

    xs = {}
    for j, p in enumerate(PARTS):
        c = lin(cond, f"{p}_cond_emb")[:, None]
        x = torch.cat([c, sd[f"{p}_tok_emb.weight"][idx[:, j]]], dim=1)
        xs[p] = block(p, 0, x + sd[f"{p}_pos_embed.embed"][: x.shape[1]].transpose(0, 1))
    for i in range(1, LAYERS):
        ns = {p: ln(xs[p], f"{p}_ln_{i}") for p in PARTS}
        for p in PARTS:
            y = torch.cat([ns[q] for q in PARTS if q != p], dim=-1)
            for m in (0, 2, 4):
                y = F.gelu(lin(y, f"{p}_fuse_{i}.mlp.{m}"))
            xs[p] = block(p, i, ns[p] + 1.0 * y)
    return torch.stack([ln(xs[p], f"{p}_ln_f") @ sd[f"{p}_head.weight"].T for p in PARTS], dim=1)


def official_vq_sd(seed: int = 0, widths=(8, 16), n_codes: int = K) -> dict[str, torch.Tensor]:
    """Keys and shapes of reference §8.1 (HumanML3D dims; widths W = D scaled down from the
    paper's 64 (Root) / 128 for speed), random values."""
    g = torch.Generator().manual_seed(seed)
    sd = {}

    def conv(key, c_out, c_in, k):
        sd[f"{key}.weight"] = torch.randn(c_out, c_in, k, generator=g) / math.sqrt(c_in * k)
        sd[f"{key}.bias"] = torch.randn(c_out, generator=g) * 0.05

    for p, c in H3D_DIMS.items():
        W = widths[0] if p == "Root" else widths[1]
        e, d = f"vqvae.enc_{p}.model", f"vqvae.dec_{p}.model"
        conv(f"{e}.0", W, c, 3)
        conv(f"{d}.0", W, W, 3)
        for s in (2, 3):
            conv(f"{e}.{s}.0", W, W, 4)
            for u in range(3):
                for pre in (f"{e}.{s}.1.model.{u}", f"{d}.{s}.0.model.{u}"):
                    conv(f"{pre}.conv1", W, W, 3)
                    conv(f"{pre}.conv2", W, W, 1)
            conv(f"{d}.{s}.2", W, W, 3)
        conv(f"{e}.4", W, W, 3)
        conv(f"{d}.4", W, W, 3)
        conv(f"{d}.6", c, W, 3)
        sd[f"vqvae.quantizer_{p}.codebook"] = torch.randn(n_codes, W, generator=g)
    return sd


def official_vq_reference(sd, p, x):
    """Official encoder -> nearest code -> decoder of part p; x (B, T, C) -> (ids, recon)."""
    def conv(h, key, stride=1, pad=1, dil=1):
        return F.conv1d(h, sd[f"{key}.weight"], sd[f"{key}.bias"], stride, pad, dil)

    def res(h, pre):
        for u, dil in enumerate((9, 3, 1)):
            h = h + conv(F.relu(conv(F.relu(h), f"{pre}.model.{u}.conv1", pad=dil, dil=dil)), f"{pre}.model.{u}.conv2", pad=0)
        return h

    e, d = f"vqvae.enc_{p}.model", f"vqvae.dec_{p}.model"
    h = F.relu(conv(x.transpose(1, 2), f"{e}.0"))
    for s in (2, 3):
        h = res(conv(h, f"{e}.{s}.0", stride=2), f"{e}.{s}.1")
    z = conv(h, f"{e}.4").transpose(1, 2)                                # (B, L, D)
    book = sd[f"vqvae.quantizer_{p}.codebook"]
    ids = torch.cdist(z, book[None].expand(z.shape[0], -1, -1)).argmin(-1)
    h = F.relu(conv(book[ids].transpose(1, 2), f"{d}.0"))
    for s in (2, 3):
        h = conv(F.interpolate(res(h, f"{d}.{s}.0"), scale_factor=2, mode="nearest"), f"{d}.{s}.2")
    h = conv(F.relu(conv(h, f"{d}.4")), f"{d}.6")
    return ids, h.transpose(1, 2)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def trans_sd():
    return official_transformer_sd()


def test_converted_transformer_matches_official_formulas(trans_sd):
    model = convert_transformer(trans_sd, n_heads=HEADS)
    assert model.cfg.d_model == D and model.cfg.n_layers == LAYERS and model.cfg.cond_dim == COND
    g = torch.Generator().manual_seed(1)
    idx = torch.randint(0, K + 3, (2, 6, 9), generator=g)
    cond = torch.randn(2, COND, generator=g)
    with torch.no_grad():
        ref = official_forward(trans_sd, idx, cond)
        got = model(idx, cond)
    assert got.shape == (2, 6, 10, K + 1)
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    # greedy tokens of the official B=1 sampler (full prefix each step) equal the native sampler's
    res = sample(model, cond[:1], max_tokens=12)
    seq = torch.zeros(1, 6, 0, dtype=torch.long)
    for _ in range(12):
        nxt = official_forward(trans_sd, seq, cond[:1])[:, :, -1].argmax(-1)
        if bool((nxt == K).any()):
            break
        seq = torch.cat([seq, nxt[:, :, None]], 2)
    assert int(res.lengths[0]) == seq.shape[2]
    assert torch.equal(res.tokens[0, :, : seq.shape[2]], seq[0])


def test_converted_vq_matches_official_formulas():
    sd = official_vq_sd()
    vq = convert_vq(sd)
    assert vq.dataset == "humanml3d" and (vq.cfg.root_width, vq.cfg.width, vq.cfg.codebook_size) == (8, 16, K)
    g = torch.Generator().manual_seed(2)
    parts = {p: torch.randn(1, 16, c, generator=g) for p, c in H3D_DIMS.items()}
    ids = vq.encode(parts)
    rec = vq.decode(ids)
    for p in ("Root", "L_Arm"):
        ref_ids, ref_rec = official_vq_reference(sd, p, parts[p])
        assert torch.equal(ids[p], ref_ids)
        torch.testing.assert_close(rec[p], ref_rec, atol=1e-4, rtol=1e-4)


def test_strict_mismatch_report_lists_every_problem(trans_sd):
    bad = dict(trans_sd)
    del bad["Backbone_block_1.attn.query.weight"]
    bad["Root_block_0.attn.extra"] = torch.zeros(3)
    bad["L_Arm_fuse_2.mlp.2.weight"] = torch.zeros(D, 7)
    with pytest.raises(ConvertError) as info:
        convert_transformer(bad, n_heads=HEADS)
    err = info.value
    assert err.missing == ["Backbone_block_1.attn.query.weight"]
    assert err.unexpected == ["Root_block_0.attn.extra"]
    assert err.mismatched == [("L_Arm_fuse_2.mlp.2.weight", (D, (5 * D + D) // 2), (D, 7))]
    msg = str(err)
    assert "missing keys (1): Backbone_block_1.attn.query.weight" in msg
    assert f"L_Arm_fuse_2.mlp.2.weight expected [{D}, {(5 * D + D) // 2}] got [{D}, 7]" in msg
    # a regenerated-table mismatch is reported too
    bad = dict(trans_sd)
    bad["R_Leg_pos_embed.embed"] = bad["R_Leg_pos_embed.embed"] + 0.5
    with pytest.raises(ConvertError, match="R_Leg_pos_embed.embed differs"):
        convert_transformer(bad, n_heads=HEADS)


def test_cli_converts_pth_files_into_a_loadable_checkpoint(tmp_path, trans_sd, capsys):
    torch.save({"net": official_vq_sd(n_codes=2 * K)}, tmp_path / "vq_2k.pth")
    torch.save({"trans": trans_sd}, tmp_path / "trans.pth")
    np.save(tmp_path / "mean.npy", np.arange(263, dtype=np.float32))
    np.save(tmp_path / "std.npy", np.ones(263, dtype=np.float32))
    # a VQ-VAE with another codebook size than the transformer's is refused ...
    rc = cli_main(["convert-official", "--vq", str(tmp_path / "vq_2k.pth"), "--trans", str(tmp_path / "trans.pth"),
                   "--out", str(tmp_path / "bad"), "--heads", str(HEADS)])
    assert rc == 2 and not (tmp_path / "bad" / "config.json").exists()
    # ... and a matching pair converts
    vq_sd = official_vq_sd()
    torch.save({"net": vq_sd}, tmp_path / "vq.pth")
    out = tmp_path / "ckpt"
    rc = cli_main(["convert-official", "--vq", str(tmp_path / "vq.pth"), "--trans", str(tmp_path / "trans.pth"),
                   "--out", str(out), "--heads", str(HEADS), "--mean", str(tmp_path / "mean.npy"),
                   "--std", str(tmp_path / "std.npy")])
    assert rc == 0
    ck = load_checkpoint(out)
    assert ck.cond_dim == COND != 512   # a condition no CLIP model builds: precomputed features only
    assert ck.text_encoder == {"kind": "precomputed"} and "--text-feature" in capsys.readouterr().out
    torch.save({"trans": official_transformer_sd(cond=512)}, tmp_path / "trans512.pth")   # the official width
    assert cli_main(["convert-official", "--vq", str(tmp_path / "vq.pth"), "--trans", str(tmp_path / "trans512.pth"),
                     "--out", str(tmp_path / "ck512"), "--heads", str(HEADS)]) == 0
    assert load_checkpoint(tmp_path / "ck512").text_encoder == {"kind": "clip", "side": False}
    assert "--text-feature" not in capsys.readouterr().out
    np.testing.assert_array_equal(ck.mean, np.arange(263, dtype=np.float32))
    idx = torch.randint(0, K, (1, 6, 4))
    cond = torch.randn(1, COND)
    with torch.no_grad():
        torch.testing.assert_close(ck.transformer(idx, cond), official_forward(trans_sd, idx, cond), atol=1e-4, rtol=1e-4)
    # a file without the official wrapper key is a one-line user error
    torch.save({"model": vq_sd}, tmp_path / "wrong.pth")
    assert cli_main(["convert-official", "--vq", str(tmp_path / "wrong.pth"), "--trans", str(tmp_path / "trans.pth"),
                     "--out", str(tmp_path / "x")]) == 2
