"""Part-coordinated transformer: parameter counts, Eq. 3 information flow, variants."""
from __future__ import annotations

import pytest
import torch

from parco.config import ConfigError, TransformerConfig
from parco.sampling import PRECISIONS, decode_plan
from parco.skeleton import PARTS, UpLowPart
from parco.transformer import ParCoTransformer


pytestmark = pytest.mark.usefixtures("torch_one_thread_seeded")


def _scaled(model, std=0.3):
    """Weights drawn larger than the N(0, 0.02) init so cross-part effects are far above rounding."""
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim >= 2:
                p.normal_(0.0, std)
    return model


def _meta(cfg):
    with torch.device("meta"):
        return ParCoTransformer(cfg)


def test_paper_parameter_counts_exact():
    counts = _meta(TransformerConfig.preset("paper")).parameter_counts()
    assert counts == {"trainable": 165_974_016, "fixed": 78_336, "total": 166_052_352}
    m = _meta(TransformerConfig.preset("paper"))
    assert list(m.parts) == [p.value for p in PARTS]            # ModuleDict keyed by BodyPart name, canonical order
    for part in m.parts.values():                               # reference §9, per part
        assert sum(p.numel() for p in part.coord.parameters()) == 13 * (1_246_464 + 512)  # fuse MLPs + pre-fuse LNs
        assert sum(p.numel() for p in part.blocks.parameters()) == 14 * 789_760
        assert part.tok_emb.weight.numel() == 131_840 and sum(p.numel() for p in part.cond_emb.parameters()) == 131_328
        assert sum(p.numel() for p in part.ln_f.parameters()) + part.head.weight.numel() == 131_840


def test_parts_are_modules_keyed_by_name_and_own_their_weights():
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8))
    keys = list(model.state_dict())
    assert all(k.startswith("parts.") for k in keys)
    for name, part in model.parts.items():
        own = [k for k in keys if k.startswith(f"parts.{name}.")]
        assert len(own) == len(keys) // 6 and f"parts.{name}.coord.1.fuse.0.weight" in own
        assert tuple(part.coord["1"].fuse[0].weight.shape) == (96, 5 * 32)
    uplow = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8, parts="uplow"))
    assert list(uplow.parts) == [p.value for p in UpLowPart]


@pytest.mark.parametrize("preset, overrides, total", [
    ("paper", {"fuse": False}, 166_052_352 - 6 * 13 * (1_246_464 + 512)),
    ("small", {}, None), ("tiny", {}, None)])
def test_preset_counts_follow_the_per_part_formula(preset, overrides, total):
    cfg = TransformerConfig.preset(preset, **overrides)
    d, L, V, C = cfg.d_model, cfg.n_layers, cfg.vocab_size, cfg.cond_dim
    block = 2 * 2 * d + 4 * (d * d + d) + (d * 4 * d + 4 * d) + (4 * d * d + d)
    h = (5 * d + d) // 2
    fuse = 2 * d + (5 * d * h + h) + (h * d + d) + (d * d + d) if cfg.fuse else 0
    per_part = V * d + (C * d + d) + cfg.block_size * d + L * block + (L - 1) * fuse + 2 * d + cfg.n_outputs * d
    got = _meta(cfg).parameter_counts()["total"]
    assert got == 6 * per_part
    if total is not None:
        assert got == total


def test_config_presets_and_round_trip():
    cfg = TransformerConfig.preset("tiny", cond_dim=390, parts="uplow")
    assert TransformerConfig.from_dict(cfg.to_dict()) == cfg
    assert (cfg.end_id, cfg.pad_id, cfg.mask_id, cfg.n_outputs) == (64, 65, 66, 65)
    with pytest.raises(ConfigError, match="divisible"):
        TransformerConfig.preset("tiny", n_heads=5)
    with pytest.raises(ConfigError, match="unknown transformer preset"):
        TransformerConfig.preset("huge")


@pytest.mark.parametrize("part", [0, 3, 5])
def test_information_flow_of_eq3(part):
    """Changing part p's input token at position j changes the logits of every part at output
    positions > j (position k+1 reads token k) and nowhere else."""
    model = _scaled(ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8))).eval()
    idx = torch.randint(0, 64, (1, 6, 10))
    cond = torch.randn(1, 8)
    j = 4
    idx2 = idx.clone()
    idx2[0, part, j] = (idx[0, part, j] + 7) % 64
    with torch.no_grad():
        diff = (model(idx, cond) - model(idx2, cond)).abs().amax(-1)[0]  # (P, t+1)
    assert torch.all(diff[:, : j + 1] == 0)
    assert torch.all(diff[:, j + 1:] > 1e-4)


def test_without_coordination_parts_are_independent():
    model = _scaled(ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8, fuse=False))).eval()
    assert all(len(part.coord) == 0 for part in model.parts.values())
    idx = torch.randint(0, 64, (1, 6, 6))
    idx2 = idx.clone()
    idx2[0, 2, 1] = (idx[0, 2, 1] + 1) % 64
    cond = torch.randn(1, 8)
    with torch.no_grad():
        diff = (model(idx, cond) - model(idx2, cond)).abs().amax((-1, -2))[0]
    assert diff[2] > 0 and torch.all(diff[[0, 1, 3, 4, 5]] == 0)


@pytest.mark.parametrize("overrides", [{}, {"parts": "uplow"}, {"fuse_variant": "paper"}, {"alpha": 0.5},
                                       {"fuse": False}])
def test_variants_run_and_kv_steps_match_full_forward(overrides):
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8, **overrides)).eval()
    P = model.cfg.n_parts
    idx = torch.randint(0, 64, (2, P, 5))
    cond = torch.randn(2, 8)
    with torch.no_grad():
        full = model(idx, cond)
        for precision in PRECISIONS:
            plan = decode_plan(model, precision)
            cache = plan.new_cache(2)
            steps = [plan.step(None, cond, cache, 0)] + [plan.step(idx[:, :, k:k + 1], None, cache, k + 1)
                                                         for k in range(3)]
            steps.append(plan.step(idx[:, :, 3:5], None, cache, 4))     # two positions at once
            got = torch.cat(steps, 2)
            assert full.shape == got.shape == (2, P, 6, 65)
            if precision == "fp32":
                torch.testing.assert_close(got, full, atol=1e-5, rtol=1e-5)
            else:  # reduced-precision weights: close, not exact
                assert float((got - full).abs().max()) < 0.05 * float(full.abs().max()), precision


def test_bad_inputs_raise_readable_errors():
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8))
    with pytest.raises(ValueError, match=r"idx must be \(B, 6, t\)"):
        model(torch.zeros(1, 5, 2, dtype=torch.long), torch.zeros(1, 8))
    with pytest.raises(ValueError, match="exceeds block_size"):
        model(torch.zeros(1, 6, 51, dtype=torch.long), torch.zeros(1, 8))


@pytest.mark.slow
def test_paper_preset_builds_and_samples_on_cpu():
    from parco.sampling import sample

    model = ParCoTransformer(TransformerConfig.preset("paper")).eval()
    res = sample(model, torch.randn(1, 512), max_tokens=3, min_tokens=3)
    assert res.tokens.shape == (1, 6, 3) and int(res.lengths[0]) == 3


@pytest.mark.parametrize("overrides", [{}, {"fuse_variant": "paper"}, {"fuse": False}, {"parts": "uplow"}])
def test_deepened_state_starts_a_deeper_model_from_the_shallower_ones_outputs(overrides):
    from dataclasses import replace

    from parco.transformer import deepened_state

    cfg = TransformerConfig.preset("tiny", cond_dim=12, **overrides)
    source = _scaled(ParCoTransformer(cfg), std=0.1).eval()
    deep = ParCoTransformer(replace(cfg, n_layers=cfg.n_layers + 2)).eval()
    deep.load_state_dict(deepened_state(deep, source.state_dict(), cfg.n_layers))   # strict: every key given
    idx, cond = torch.randint(0, cfg.vocab_size, (3, cfg.n_parts, 9)), torch.randn(3, 12)
    want = source(idx, cond)
    assert torch.allclose(deep(idx, cond), want, atol=1e-4 * float(want.abs().max()))
    # the new layers learn: their output projections get gradients at once
    deep.train()
    deep(idx, cond).logsumexp(-1).sum().backward()
    stream = deep.parts[cfg.part_names[0]]
    assert stream.blocks[cfg.n_layers].mlp["proj"].weight.grad.abs().max() > 0
    assert stream.blocks[cfg.n_layers].attn.proj.weight.grad.abs().max() > 0
    with pytest.raises(ValueError, match="layers must be in"):
        deepened_state(deep, source.state_dict(), 0)
