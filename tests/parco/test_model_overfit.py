"""The tiny transformer memorises 4 condition -> token-sequence pairs exactly.

A minimal stage-2 loop with the official target construction (reference §4.5): per part
the codes, then End, then Pad up to 51; input = the first 50 ids (the model sees
[cond, ids 0..49]); cross-entropy over 51 positions ignoring Pad, averaged per sample,
summed over parts. Masking (pkeep) and dropout are off so the test is short. The
bf16 and int8 weight modes must reproduce the memorised greedy tokens. The
conditions are fixed random 384-d vectors standing in for four MiniLM text features.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from parco.config import TransformerConfig
from parco.sampling import sample
from parco.transformer import ParCoTransformer


def _targets(cfg, codes: list[torch.Tensor]) -> torch.Tensor:
    """(B, P, 51) ids: codes (P, L_b), End, Pad."""
    out = torch.full((len(codes), cfg.n_parts, cfg.block_size), cfg.pad_id, dtype=torch.long)
    for b, c in enumerate(codes):
        out[b, :, : c.shape[1]] = c
        out[b, :, c.shape[1]] = cfg.end_id
    return out


def test_tiny_preset_memorises_four_pairs():
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        cfg = TransformerConfig.preset("tiny", cond_dim=384, dropout=0.0)
        model = ParCoTransformer(cfg)
        g = torch.Generator().manual_seed(1)
        codes = [torch.randint(0, cfg.codebook_size, (6, n), generator=g) for n in (3, 6, 9, 12)]
        cond = torch.randn(4, 384, generator=g)
        target = _targets(cfg, codes)                              # (4, 6, 51)
        inputs = target[:, :, : cfg.max_tokens]                    # (4, 6, 50)
        opt = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.5, 0.9))
        solved_at = None
        for it in range(1, 601):
            model.train()
            logits = model(inputs, cond)                           # (4, 6, 51, K+1)
            ce = F.cross_entropy(logits.permute(0, 3, 1, 2), target, ignore_index=cfg.pad_id, reduction="none")
            valid = (target != cfg.pad_id).float()
            loss = ((ce * valid).sum(-1) / valid.sum(-1)).mean(0).sum()  # per sample, batch mean, sum of parts
            opt.zero_grad()
            loss.backward()
            opt.step()
            if it % 25 == 0:
                model.eval()
                res = sample(model, cond)
                if res.lengths.tolist() == [3, 6, 9, 12] and all(
                        torch.equal(res.tokens[b, :, : c.shape[1]], c) for b, c in enumerate(codes)):
                    solved_at = it
                    break
        assert solved_at is not None, f"not memorised after 600 steps (loss {float(loss):.3f})"
        # the reduced-precision weight modes keep the greedy tokens of this trained model
        for precision in ("bf16", "int8"):
            fast = sample(model, cond, precision=precision)
            assert torch.equal(fast.tokens, res.tokens) and torch.equal(fast.lengths, res.lengths), precision
    finally:
        torch.set_num_threads(n_threads)
