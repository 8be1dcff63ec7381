"""Stage-2 data construction, loss and schedules against hand-written references."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from parco.train.loop import CSVLog, autocast, lr_at
from parco.train.t2m_data import (Vocab, build_target, drop_edge_token, item_picker, make_batch, mask_inputs,
                                  self_feed, t2m_loss)

V = Vocab(512)


def test_uniform_item_draws_are_the_official_draws():
    """A run without the option keeps its batches: the same draws as ``rng.integers`` from the same state."""
    pick = item_picker([3, 50, 7, 12], "uniform")
    got = pick(np.random.default_rng(5), 1000)
    assert np.array_equal(got, np.random.default_rng(5).integers(0, 4, size=1000))


def test_token_weighted_draws_follow_the_code_counts():
    lengths = np.array([1, 4, 10, 35, 50])
    counts = np.bincount(item_picker(lengths, "tokens")(np.random.default_rng(0), 200_000), minlength=5)
    expected = 200_000 * lengths / lengths.sum()
    assert counts.sum() == 200_000
    # every item within 4 binomial standard deviations of its share; the 1-code item is still drawn
    assert np.all(np.abs(counts - expected) < 4 * np.sqrt(expected * (1 - lengths / lengths.sum())))
    assert counts[0] > 0


def test_item_picker_refuses_unknown_weights_and_empty_items():
    with pytest.raises(ValueError, match="expected one of uniform, tokens"):
        item_picker([1, 2], "length")
    with pytest.raises(ValueError, match="positive length"):
        item_picker([3, 0], "tokens")
    with pytest.raises(ValueError, match="positive length"):
        item_picker([], "uniform")


def test_vocab_ids_are_official():
    assert (V.end, V.pad, V.mask) == (512, 513, 514)


def test_target_is_codes_end_then_pad():
    codes = np.arange(12).reshape(6, 2)
    tgt = build_target(codes, V)
    assert tgt.shape == (6, 51)
    assert np.array_equal(tgt[:, :2], codes) and (tgt[:, 2] == 512).all() and (tgt[:, 3:] == 513).all()
    long = build_target(np.zeros((6, 60), np.int64), V)  # > 50 codes: cut so End still fits
    assert (long[:, :50] == 0).all() and (long[:, 50] == 512).all()


def test_edge_drop_rate_and_sides():
    codes = np.arange(6 * 10).reshape(6, 10)
    rng = np.random.default_rng(0)
    outcomes = {"first": 0, "last": 0, "none": 0}
    for _ in range(3000):
        out = drop_edge_token(codes, rng)
        assert out.shape[0] == 6
        if out.shape[1] == 10:
            outcomes["none"] += 1
        elif np.array_equal(out, codes[:, 1:]):
            outcomes["first"] += 1
        else:
            assert np.array_equal(out, codes[:, :-1])  # all parts together
            outcomes["last"] += 1
    assert abs(outcomes["none"] / 3000 - 2 / 3) < 0.03
    assert abs(outcomes["first"] - outcomes["last"]) < 120
    single = np.zeros((6, 1), np.int64)
    assert all(drop_edge_token(single, rng).shape == (6, 1) for _ in range(20))


def test_masking_keeps_04_independently_per_part():
    rng = np.random.default_rng(1)
    samples = [np.full((6, 50), 7, np.int64) for _ in range(64)]
    inp, tgt = make_batch(samples, rng, V, drop_p=0.0)
    assert inp.shape == (64, 6, 50) and tgt.shape == (64, 6, 51)
    masked = inp == V.mask
    assert abs(float(masked.float().mean()) - 0.6) < 0.02
    # unmasked input ids equal the target's first 50 ids
    assert torch.equal(inp[~masked], tgt[:, :, :50][~masked])
    # independent per part: masks of two parts agree about as often as chance (0.6^2 + 0.4^2)
    agree = float((masked[:, 0] == masked[:, 1]).float().mean())
    assert abs(agree - 0.52) < 0.03


def test_masking_helper_draws_what_make_batch_draws():
    """make_batch's corruption is mask_inputs on the untrimmed input: the same generator state gives the same ids."""
    samples = [np.full((6, 30), 3, np.int64) for _ in range(8)]
    inp, tgt = make_batch(samples, np.random.default_rng(5), V, drop_p=0.0, pkeep=0.7)
    clean, _ = make_batch(samples, np.random.default_rng(5), V, drop_p=0.0, pkeep=1.0)
    rng = np.random.default_rng(5)
    for _ in samples:   # make_batch's edge-drop draws come first (one per sample, also at drop_p 0)
        rng.random()
    assert np.array_equal(mask_inputs(clean.numpy().copy(), rng, V, 0.7), inp.numpy())


def test_self_feed_draws_the_models_codes_at_the_rate_asked():
    """Scheduled sampling: only codes are replaced (End and Pad stay), at about ``p``, by draws that follow the
    model's distribution for that position restricted to its top-k codes; End is never drawn."""
    K = 8
    v = Vocab(K)
    B, P, T = 400, 2, 6
    inp = np.full((B, P, T), 1, np.int64)
    inp[:, :, 4], inp[:, :, 5] = v.end, v.pad
    logits = torch.full((B, P, T + 1, K + 1), -30.0)
    logits[..., 2], logits[..., 3], logits[..., 4] = 0.0, np.log(3.0), -1.0   # codes 3 and 2 at 3:1, then code 4
    logits[..., K] = 10.0   # End most likely: never drawn
    out = self_feed(inp, logits, np.random.default_rng(0), v, 0.5, top_k=2)  # the top 2 codes: 3 and 2
    assert (inp == 1)[:, :, :4].all() and np.array_equal(out[:, :, 4:], inp[:, :, 4:])
    changed = out[:, :, :4] != 1
    assert abs(changed.mean() - 0.5) < 0.03
    drawn = out[:, :, :4][changed]
    assert set(np.unique(drawn)) <= {2, 3} and abs((drawn == 3).mean() - 0.75) < 0.04
    full = self_feed(inp, logits, np.random.default_rng(0), v, 1.0, top_k=0)[:, :, :4]
    assert set(np.unique(full)) <= {2, 3, 4} and (full == 4).any()
    assert np.array_equal(full, self_feed(inp, logits, np.random.default_rng(0), v, 1.0, top_k=0)[:, :, :4])
    assert np.array_equal(self_feed(inp, logits, np.random.default_rng(1), v, 0.0), inp)


def test_clean_batch_for_validation():
    rng = np.random.default_rng(2)
    inp, tgt = make_batch([np.ones((6, 5), np.int64)], rng, V, drop_p=0.0, pkeep=1.0)
    assert torch.equal(inp, tgt[:, :, :50]) and int(tgt[0, 0, 5]) == V.end


def test_loss_matches_per_sample_reference():
    torch.manual_seed(0)
    B, P, T, K = 3, 6, 51, 16
    logits = torch.randn(B, P, T, K + 1)
    tgt = torch.randint(0, K + 1, (B, P, T))
    tgt[0, :, 10:] = K + 1
    tgt[1, :, 3:] = K + 1
    total, per_part = t2m_loss(logits, tgt, K + 1)
    ref = 0.0
    for p in range(P):
        part = 0.0
        for b in range(B):
            keep = tgt[b, p] != K + 1
            part += F.cross_entropy(logits[b, p][keep], tgt[b, p][keep]) / B
        assert math.isclose(float(per_part[p]), float(part), rel_tol=1e-5)
        ref += part
    assert math.isclose(float(total), float(ref), rel_tol=1e-5)


@pytest.mark.parametrize("step, expected", [
    (0, 2e-4 * 2 / 1001), (997, 2e-4 * 999 / 1001), (998, 2e-4 * 1000 / 1001), (999, 2e-4),
    (999 + 199_999, 2e-4), (999 + 200_000, 1e-5), (999 + 299_999, 1e-5)])
def test_vq_schedule_is_official(step, expected):
    assert math.isclose(lr_at(step, 2e-4, warmup=999, milestones=(200_000,), gamma=0.05), expected, rel_tol=1e-9)


def test_t2m_schedule_is_official():
    assert lr_at(0, 1e-4, milestones=(150_000,)) == 1e-4
    assert math.isclose(lr_at(150_000, 1e-4, milestones=(150_000,)), 5e-6)


def test_csv_log_appends_with_fixed_header(tmp_path):
    log = CSVLog(tmp_path / "m.csv")
    log.write({"step": 1, "loss": 0.5})
    CSVLog(tmp_path / "m.csv").write({"step": 2, "loss": 0.25, "extra": 9})  # reopened: header kept
    rows = CSVLog(tmp_path / "m.csv").read()
    assert rows == [{"step": "1", "loss": "0.5"}, {"step": "2", "loss": "0.25"}]


def test_trimming_all_pad_tail_leaves_loss_and_gradients_unchanged():
    from parco.config import TransformerConfig
    from parco.transformer import ParCoTransformer

    torch.manual_seed(0)
    cfg = TransformerConfig.preset("tiny", cond_dim=8)
    model = ParCoTransformer(cfg).eval()  # no dropout: both runs are deterministic
    vocab = Vocab(cfg.codebook_size)
    samples = [np.random.default_rng(i).integers(0, 64, (6, n)) for i, n in enumerate((3, 7, 5))]
    cond = torch.randn(3, 8)
    results = []
    for trim in (False, True):
        inp, tgt = make_batch(samples, np.random.default_rng(5), vocab, trim=trim)
        model.zero_grad()
        loss, _ = t2m_loss(model(inp, cond), tgt, vocab.pad)
        loss.backward()
        results.append((inp.shape, loss.detach(), model.parts["Root"].tok_emb.weight.grad.clone()))
    (full_shape, full_loss, full_grad), (trim_shape, trim_loss, trim_grad) = results
    assert full_shape == (3, 6, 50) and trim_shape == (3, 6, 7)  # longest: 7 codes + End = 8 targets
    assert torch.allclose(full_loss, trim_loss, atol=1e-6) and torch.allclose(full_grad, trim_grad, atol=1e-6)


@pytest.mark.parametrize(("enabled", "cpu", "dtype"), [(True, True, torch.bfloat16), (True, False, torch.float32),
                                                      (False, True, torch.float32)])
def test_cpu_autocast_only_when_asked(enabled, cpu, dtype):
    """``--cpu-amp`` (``cpu=True``) turns bf16 autocast on for a CPU step; without it a CPU step stays float32, as
    does ``--no-amp`` with it."""
    lin = torch.nn.Linear(8, 4)
    with autocast(torch.device("cpu"), enabled, cpu=cpu):
        y = lin(torch.randn(3, 8))
    assert y.dtype == dtype and lin.weight.dtype == torch.float32  # master weights stay float32


@pytest.mark.parametrize(("native", "warned"), [(False, True), (True, False), (None, False)])
def test_cpu_amp_warns_once_where_bf16_is_not_native(monkeypatch, capsys, native, warned):
    from parco.train import loop

    monkeypatch.setattr(loop, "cpu_bf16_native", lambda: native)
    loop.warn_cpu_amp(torch.device("cpu"), True)
    loop.warn_cpu_amp(torch.device("cpu"), False)
    err = capsys.readouterr().err
    assert (len(err.splitlines()) == 1 and "no native bf16" in err) if warned else err == ""
