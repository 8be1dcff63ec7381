"""Checkpoint directory round trip (safetensors + config.json) and its failure messages."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from parco.checkpoint import (SCHEMA, SCHEMA_V1, Checkpoint, load_checkpoint, migrate_transformer_v1, save_checkpoint,
                              stored_half)
from parco.config import TransformerConfig, VQConfig
from parco.errors import ContractError
from parco.sampling import sample
from parco.transformer import ParCoTransformer
from parco.vqvae import ParCoVQVAE


pytestmark = pytest.mark.usefixtures("torch_one_thread_seeded")


@pytest.fixture
def models():
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d")
    vq.train()
    vq({n: torch.randn(2, 16, d) for n, d in vq.part_dims.items()})   # non-zero codebooks
    trans = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=390, fuse_variant="paper"))
    return vq.eval(), trans.eval()


def test_round_trip_restores_models_stats_and_metadata(tmp_path, models):
    vq, trans = models
    mean, std = np.linspace(-1, 1, 263).astype(np.float32), np.full(263, 0.5, np.float32)
    spec = {"kind": "minilm", "side": True}
    save_checkpoint(tmp_path / "ck", Checkpoint("humanml3d", vq, trans, mean, std, spec, extra={"iteration": 12},
                                                extra_tensors={"opt.step": torch.tensor([12.0])}))
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == [
        "config.json", "extra.safetensors", "stats.safetensors", "transformer.safetensors", "vqvae.safetensors"]
    ck = load_checkpoint(tmp_path / "ck")
    assert ck.transformer.cfg == trans.cfg and ck.vqvae.cfg == vq.cfg and ck.cond_dim == 390
    assert ck.text_encoder == spec and ck.extra == {"iteration": 12} and float(ck.extra_tensors["opt.step"]) == 12
    np.testing.assert_array_equal(ck.mean, mean)
    np.testing.assert_array_equal(ck.std, std)
    cond = torch.randn(2, 390)
    assert torch.equal(sample(ck.transformer, cond).tokens, sample(trans, cond).tokens)
    for name in vq.part_names:
        assert torch.equal(ck.vqvae.parts[name].quantizer.codebook, vq.parts[name].quantizer.codebook)
    parts = {n: torch.randn(1, 8, d) for n, d in vq.part_dims.items()}
    assert all(torch.equal(a, b) for a, b in zip(ck.vqvae.encode(parts).values(), vq.encode(parts).values()))


def test_vq_only_checkpoint_and_error_messages(tmp_path, models):
    vq, trans = models
    save_checkpoint(tmp_path / "vq", Checkpoint("humanml3d", vqvae=vq))
    ck = load_checkpoint(tmp_path / "vq")
    assert ck.transformer is None and ck.mean is None and ck.cond_dim is None
    with pytest.raises(ContractError, match="no such file"):
        load_checkpoint(tmp_path / "nothing")
    # weights that do not fit the stored config are refused with the file named
    save_checkpoint(tmp_path / "t", Checkpoint("humanml3d", transformer=trans))
    meta = json.loads((tmp_path / "t" / "config.json").read_text())
    meta["transformer_config"]["d_model"] = 64
    (tmp_path / "t" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ContractError, match="transformer.safetensors: weights do not match"):
        load_checkpoint(tmp_path / "t")
    (tmp_path / "vq" / "vqvae.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ContractError, match="not a readable safetensors"):
        load_checkpoint(tmp_path / "vq")
    with pytest.raises(ContractError, match="built for 'humanml3d'"):
        save_checkpoint(tmp_path / "x", Checkpoint("kit", vqvae=vq))


V1_DIR = Path(__file__).parent / "data" / "transformer_v1"


@pytest.mark.parametrize("spec, match", [
    ({"kind": "minilm", "side": True, "phases": "3"}, "phase slots '3' unusable"),
    ({"kind": "minilm", "side": "slots"}, "builds a 2694-value condition, the transformer takes 390"),
    ({"kind": "glove"}, "kind 'glove' unknown"),
    ("minilm", "spec 'minilm' unusable"),
])
def test_a_stored_text_spec_that_cannot_build_the_condition_is_refused_at_load(tmp_path, models, spec, match):
    _, trans = models
    save_checkpoint(tmp_path / "ck", Checkpoint("humanml3d", transformer=trans, text_encoder=spec))
    with pytest.raises(ContractError, match=match) as err:
        load_checkpoint(tmp_path / "ck")
    assert str(err.value).startswith(str(tmp_path / "ck" / "config.json")) and "\n" not in str(err.value)


def test_v1_stacked_checkpoint_migrates_to_identical_tokens_and_logits(tmp_path):
    """``data/transformer_v1`` was written by the stacked-layout code (schema /1, every weight
    with a leading part axis) together with its greedy/categorical tokens and logits."""
    expected = json.loads((V1_DIR / "expected.json").read_text())
    assert json.loads((V1_DIR / "config.json").read_text())["schema"] == SCHEMA_V1
    ck = load_checkpoint(V1_DIR)
    cond = torch.tensor(expected["cond"])
    res = sample(ck.transformer, cond)
    assert res.tokens.tolist() == expected["greedy_tokens"] and res.lengths.tolist() == expected["greedy_lengths"]
    cat = sample(ck.transformer, cond, greedy=False, generator=torch.Generator().manual_seed(expected["categorical_seed"]))
    assert cat.tokens.tolist() == expected["categorical_tokens"]
    assert cat.lengths.tolist() == expected["categorical_lengths"]
    with torch.no_grad():
        logits = ck.transformer(torch.tensor(expected["idx"]), cond[:2])
    torch.testing.assert_close(logits, torch.tensor(expected["logits"]), atol=1e-5, rtol=1e-5)
    # re-saved in the current layout: per-part keys, same weights
    save_checkpoint(tmp_path / "v2", ck)
    assert json.loads((tmp_path / "v2" / "config.json").read_text())["schema"] == SCHEMA
    again = load_checkpoint(tmp_path / "v2")
    assert all(torch.equal(a, b) for a, b in zip(again.transformer.state_dict().values(),
                                                   ck.transformer.state_dict().values()))
    assert torch.equal(sample(again.transformer, cond).tokens, res.tokens)


def test_v1_migration_is_explicit_and_strict():
    cfg = TransformerConfig.preset("tiny", cond_dim=8, parts="uplow")
    model = ParCoTransformer(cfg)
    native = model.state_dict()
    # the v1 layout written out by hand: each stacked tensor holds the parts in canonical order
    v1 = {"tok_emb": torch.stack([native[f"parts.{p}.tok_emb.weight"] for p in cfg.part_names])}
    for key in native:
        if key.startswith("parts.Upper.") and key != "parts.Upper.tok_emb.weight":
            rest = key[len("parts.Upper."):]
            v1[rest] = torch.stack([native[f"parts.{p}.{rest}"] for p in cfg.part_names])
    migrated = migrate_transformer_v1(v1, cfg)
    assert migrated.keys() == native.keys() and all(torch.equal(migrated[k], native[k]) for k in native)
    assert torch.equal(migrated["parts.Lower.blocks.2.attn.qkv.weight"], v1["blocks.2.attn.qkv.weight"][1])
    bad = dict(v1)
    del bad["head.weight"]
    bad["blocks.0.ln1.weight"] = bad["blocks.0.ln1.weight"][:1]
    bad["extra.thing"] = torch.zeros(1)
    with pytest.raises(ContractError, match=r"missing keys \(1\): head.weight; unexpected keys \(1\): extra.thing; "
                                            r"wrong shapes \(1\): blocks.0.ln1.weight expected \[2, 32\] got \[1, 32\]"):
        migrate_transformer_v1(bad, cfg, "old.safetensors")


def test_shipped_default_checkpoint_is_current_layout():
    from parco.model_zoo import DEFAULT_DIR

    meta = json.loads((DEFAULT_DIR / "config.json").read_text())
    assert meta["schema"] == SCHEMA
    ck = load_checkpoint(DEFAULT_DIR)
    assert list(ck.transformer.parts) == list(ck.transformer.cfg.part_names)


def test_half_storage_halves_the_file_and_loads_rounded_weights_into_float32(tmp_path, models):
    vq, trans = models
    save_checkpoint(tmp_path / "full", Checkpoint("humanml3d", vq, trans))
    save_checkpoint(tmp_path / "half", Checkpoint("humanml3d", vq, trans), half=("transformer",))
    size = lambda d, f: (tmp_path / d / f).stat().st_size  # noqa: E731
    assert size("half", "transformer.safetensors") < 0.51 * size("full", "transformer.safetensors")
    assert size("half", "vqvae.safetensors") == size("full", "vqvae.safetensors")
    assert json.loads((tmp_path / "half" / "config.json").read_text())["half"] == ["transformer"]
    assert "half" not in json.loads((tmp_path / "full" / "config.json").read_text())
    assert stored_half(tmp_path / "half") == ("transformer",) and stored_half(tmp_path / "full") == ()
    ck = load_checkpoint(tmp_path / "half")
    got = ck.transformer.state_dict()
    for k, v in trans.state_dict().items():
        assert got[k].dtype == torch.float32 and torch.equal(got[k], v.half().float()), k
    assert not torch.equal(got["parts.Root.head.weight"], trans.parts["Root"].head.weight)   # rounded, not kept
    save_checkpoint(tmp_path / "t", Checkpoint("humanml3d", transformer=trans), half=("vqvae", "transformer"))
    assert json.loads((tmp_path / "t" / "config.json").read_text())["half"] == ["transformer"]   # what is stored
    with pytest.raises(ValueError, match="half must name"):
        save_checkpoint(tmp_path / "bad", Checkpoint("humanml3d", vq, trans), half=("stats",))
    big = ParCoTransformer(trans.cfg)
    with torch.no_grad():
        big.parts["Root"].head.weight[0, 0] = 1e6
    with pytest.raises(ContractError, match="overflow float16 .*parts.Root.head.weight"):
        save_checkpoint(tmp_path / "big", Checkpoint("humanml3d", transformer=big), half=("transformer",))
