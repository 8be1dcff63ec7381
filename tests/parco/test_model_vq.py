"""EMA quantizer invariants and the part VQ-VAEs (tiny preset; paper counts on ``meta``)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from parco.config import ConfigError, VQConfig
from parco.quantizer import EMAResetQuantizer
from parco.vqvae import ParCoVQVAE, velocity_channels


pytestmark = pytest.mark.usefixtures("torch_one_thread_seeded")


# ----- parameter counts (reference §9) ------------------------------------------------------
@pytest.mark.parametrize("dataset, learnable, enc_root, dec_leg", [
    ("humanml3d", 6_347_679, 145_728, 611_122), ("kit", 6_338_451, 145_728, 615_742)])
def test_paper_vq_parameter_counts(dataset, learnable, enc_root, dec_leg):
    with torch.device("meta"):
        vq = ParCoVQVAE(VQConfig.preset("paper"), dataset)
    counts = vq.parameter_counts()
    assert counts["learnable"] == learnable and counts["codebook"] == 360_448
    assert sum(p.numel() for p in vq.parts["Root"].encoder.parameters()) == enc_root
    assert sum(p.numel() for p in vq.parts["R_Leg"].decoder.parameters()) == dec_leg
    assert len(vq.parts["Root"].state_dict()) == 67  # official: 402 keys = 6 x 67


def test_config_round_trip_and_validation():
    cfg = VQConfig.preset("tiny", mu=0.9)
    assert VQConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown keys"):
        VQConfig.from_dict({**cfg.to_dict(), "beta": 1.0})
    with pytest.raises(ConfigError, match="HumanML3D only"):
        ParCoVQVAE(VQConfig(parts="uplow"), "kit")


# ----- quantizer ---------------------------------------------------------------------------
def test_quantizer_first_training_batch_initialises_then_ema_moves_codes():
    q = EMAResetQuantizer(8, 4, mu=0.99)
    assert torch.count_nonzero(q.codebook) == 0
    q.eval()
    q(torch.randn(2, 4, 5))
    assert torch.count_nonzero(q.codebook) == 0 and not bool(q.initialized)  # eval: no init
    q.train()
    z = torch.randn(2, 4, 8)                                   # 16 latents >= K: no tiling
    x = z.permute(0, 2, 1).reshape(-1, 4)
    out = q(z)
    # reference EMA step from the init state (codebook = code_sum = x[:8], counts 1)
    book = x[:8]
    idx = torch.cdist(x, book).argmin(-1)
    assert torch.equal(out.indices.reshape(-1), idx)
    onehot = F.one_hot(idx, 8).T.float()
    code_sum = 0.99 * book + 0.01 * onehot @ x
    code_count = 0.99 * torch.ones(8) + 0.01 * onehot.sum(1)
    alive = (code_count >= 1.0)[:, None].float()
    expected = alive * code_sum / code_count[:, None] + (1 - alive) * x[:8]   # dead code k <- latent k
    torch.testing.assert_close(q.codebook, expected)
    torch.testing.assert_close(out.commit_loss, F.mse_loss(x, book[idx]))
    assert set(q.state_dict()) == {"codebook"}                 # EMA state is not saved (official)


def test_quantizer_runs_in_float32_under_bf16_autocast():
    """Training under --amp / --cpu-amp: the code choice and the EMA statistics are the float32 ones (bf16 distances
    of nearby codes pick other codes; bf16 sums round the running means)."""
    torch.manual_seed(0)
    z = torch.randn(4, 16, 64)
    ref, amp = EMAResetQuantizer(512, 16, mu=0.99), EMAResetQuantizer(512, 16, mu=0.99)
    first = torch.randn(4, 16, 256)
    for q in (ref, amp):
        q.train()
        torch.manual_seed(1)
        q(first)                                              # the same first-batch initialisation
    torch.manual_seed(2)                                      # the same dead-code reset rows
    out_ref = ref(z)
    torch.manual_seed(2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out_amp = amp(z)
    assert torch.equal(out_ref.indices, out_amp.indices)
    assert torch.equal(ref.codebook, amp.codebook) and torch.equal(ref.code_sum, amp.code_sum)
    assert out_amp.quantized.dtype == torch.float32 and torch.equal(out_ref.quantized, out_amp.quantized)


def test_quantizer_warm_start_keeps_a_loaded_codebook_through_the_first_step():
    torch.manual_seed(0)
    src = EMAResetQuantizer(8, 4, mu=0.99)
    src.codebook.copy_(torch.randn(8, 4))
    ids = torch.tensor([5, 2, 7, 0, 3, 6, 1, 4]).repeat(3)
    z = src.codebook[ids].T[None] + 0.01 * torch.randn(1, 4, 24)   # latents near the codes, shuffled
    cold = EMAResetQuantizer(8, 4, mu=0.99)
    cold.load_state_dict(src.state_dict())
    cold.train()
    cold(z)                                                   # official: re-initialised from the batch
    warm = EMAResetQuantizer(8, 4, mu=0.99)
    warm.load_state_dict(src.state_dict())
    warm.warm_start(3.0)
    warm.train()
    out = warm(z)
    assert torch.equal(out.indices.reshape(-1), ids)                             # the loaded ids
    x = z.permute(0, 2, 1).reshape(-1, 4)
    onehot = F.one_hot(ids, 8).T.float()
    expected = (0.99 * 3.0 * src.codebook + 0.01 * onehot @ x) / (0.99 * 3.0 + 0.01 * 3.0)
    torch.testing.assert_close(warm.codebook, expected)         # one EMA step from the loaded codes
    assert torch.equal(cold.quantize(x), torch.arange(8).repeat(3))              # renumbered by the batch
    with pytest.raises(ValueError, match="count"):
        warm.warm_start(0.0)


def test_quantizer_tiles_small_batches_and_lookup_is_nearest():
    q = EMAResetQuantizer(32, 3)
    q.train()
    q(torch.randn(1, 3, 5))                                    # 5 latents < 32 codes: tiled + noise
    assert bool(q.initialized) and torch.unique(q.codebook, dim=0).shape[0] == 32
    q.eval()
    z = torch.randn(4, 3, 6)
    out = q(z)
    flat = z.permute(0, 2, 1).reshape(-1, 3)
    assert torch.equal(out.indices.reshape(-1), torch.cdist(flat, q.codebook).argmin(-1))
    torch.testing.assert_close(out.quantized, q.indices_to_codes(out.indices))  # decode(indices) == output


def test_quantizer_straight_through_gradient():
    q = EMAResetQuantizer(16, 4)
    q.train()
    z = torch.randn(2, 4, 8, requires_grad=True)
    out = q(z)
    (out.quantized * torch.arange(8.0)).sum().backward()
    torch.testing.assert_close(z.grad, torch.arange(8.0).expand(2, 4, 8))


# ----- VQ-VAE ------------------------------------------------------------------------------
def _parts(vq, b=2, t=16):
    return {name: torch.randn(b, t, dim) for name, dim in vq.part_dims.items()}


def test_decode_of_encode_equals_eval_reconstruction():
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d")
    parts = _parts(vq)
    vq.train()
    vq(parts)                                                  # initialise the codebooks
    vq.eval()
    recon, losses = vq(parts)
    ids = vq.encode(parts)
    assert all(v.shape == (2, 4) and v.dtype == torch.long for v in ids.values())
    torch.testing.assert_close(ids, losses.indices)
    dec = vq.decode(ids)
    for name in vq.part_names:
        assert dec[name].shape == (2, 16, vq.part_dims[name])
        torch.testing.assert_close(dec[name], recon[name], atol=1e-5, rtol=1e-5)
    empty = vq.decode({n: torch.zeros(3, 0, dtype=torch.long) for n in vq.part_names})
    assert empty["R_Arm"].shape == (3, 0, 60)
    with pytest.raises(ValueError, match="multiple of 4"):
        vq.encode({n: torch.randn(1, 10, d) for n, d in vq.part_dims.items()})


def test_loss_terms_follow_the_official_definition():
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "kit")
    parts = _parts(vq, b=1, t=8)
    recon, losses = vq(parts)
    assert velocity_channels("Root", 7) == [4, 5, 6]
    vc = velocity_channels("R_Leg", 62)                        # 5 blocks, contacts (60, 61) excluded
    assert vc[:3] == [9, 10, 11] and vc[-1] == 59 and len(vc) == 15
    leg = F.smooth_l1_loss(recon["R_Leg"][..., vc], parts["R_Leg"][..., vc])
    torch.testing.assert_close(losses.vel["R_Leg"], leg)
    total = (sum(losses.recon.values()) + 0.02 * sum(losses.commit.values()) + 0.5 * sum(losses.vel.values()))
    torch.testing.assert_close(losses.total, total)


def test_short_training_run_lowers_reconstruction_error():
    torch.manual_seed(1)
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d")
    t = torch.linspace(0, 6.28, 32)
    basis = torch.stack([torch.sin(t * k) for k in (1, 2, 3)], -1)   # smooth motions, rank 3 in time
    parts = {n: basis @ torch.randn(3, d) * 0.5 for n, d in vq.part_dims.items()}
    batch = {n: v[None].repeat(4, 1, 1) + 0.05 * torch.randn(4, 32, v.shape[-1]) for n, v in parts.items()}
    opt = torch.optim.AdamW(vq.parameters(), lr=2e-3)
    first = None
    for _ in range(40):
        _, losses = vq(batch)
        opt.zero_grad()
        losses.total.backward()
        opt.step()
        first = first if first is not None else losses.scalars()["recon"]
    last = losses.scalars()["recon"]
    assert last < 0.5 * first, (first, last)
