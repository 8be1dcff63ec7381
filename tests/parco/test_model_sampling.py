"""KV-cached sampler against a full-recompute reference (the official scheme), stop rule, modes."""
from __future__ import annotations

import functools

import pytest
import torch

from parco.config import TransformerConfig
from parco import native
from parco.sampling import OFFICIAL_EMPTY_CODE, decode_plan, per_part_layout, resolve_backend, sample
from parco.transformer import ParCoTransformer

from decisions import assert_same_decisions

COND = 8
BACKENDS = ["torch", "native"]   # native: the C kernels of parco.native (skipped where they do not build)


def need(backend, model, precision="fp32"):
    """Skip a native case where the kernels cannot run (no compiler, no AVX-512 / AVX512-BF16)."""
    if backend == "native" and resolve_backend(model, precision, "native") != "native":
        pytest.skip(f"native decode kernels unavailable: {native.status()}")


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND)).eval()
    with torch.no_grad():
        for p in m.parameters():
            if p.ndim >= 2:
                p.normal_(0.0, 0.3)  # sharper logits than the init: End appears at varied steps
    return m


@torch.no_grad()
def reference(model, cond, max_tokens=50, mask_end=False, guidance=1.0, negative=None, contrast=0.0):
    """Full prefix through the model at every step, one sample at a time, official stop rule; with
    ``guidance`` s != 1 a second pass on the null condition (zeros) and the logits ``u + s (c - u)``; with
    ``contrast`` m != 0 a pass on ``negative`` and ``+ m (c - n)``.
    Returns per-sample (tokens (P, L), per-step last-position logits (P, steps, K+1))."""
    out = []
    end = model.cfg.end_id
    for b in range(cond.shape[0]):
        seq = torch.zeros(1, model.cfg.n_parts, 0, dtype=torch.long)
        steps = []
        for _ in range(max_tokens):
            c = logits = model(seq, cond[b:b + 1])[0, :, -1]
            if guidance != 1.0:
                null = model(seq, torch.zeros_like(cond[b:b + 1]))[0, :, -1]
                logits = null + guidance * (c - null)
            if contrast:
                logits = logits + contrast * (c - model(seq, negative[b:b + 1])[0, :, -1])
            steps.append(logits)
            if mask_end:
                logits = logits.clone()
                logits[:, end] = float("-inf")
            nxt = logits.argmax(-1)
            if bool((nxt == end).any()):
                break
            seq = torch.cat([seq, nxt[None, :, None]], 2)
        out.append((seq[0], torch.stack(steps, 1)))
    return out


@functools.lru_cache(maxsize=None)
def recompute_case(B):
    """A model with the official init, B conditions and the full-recompute reference (End masked);
    computed once for both backends."""
    torch.manual_seed(B)
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND)).eval()
    cond = torch.randn(B, COND, generator=torch.Generator().manual_seed(B))
    return model, cond, reference(model, cond, mask_end=True)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("B", [1, 8])
def test_kv_sampler_equals_full_recompute(B, backend):
    model, cond, ref = recompute_case(B)
    need(backend, model)
    res = sample(model, cond, max_tokens=50, min_tokens=50, return_logits=True, backend=backend)
    assert decode_plan(model, backend=backend).backend == backend
    assert res.tokens.shape == (B, 6, 50) and torch.all(res.lengths == 50)
    for b, (tokens, logits) in enumerate(ref):
        assert torch.equal(res.tokens[b], tokens)
        torch.testing.assert_close(res.logits[b], logits, atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def stop_case(model):
    cond = torch.randn(8, COND, generator=torch.Generator().manual_seed(11))
    return cond, reference(model, cond)


@pytest.mark.parametrize("backend", BACKENDS)
def test_stop_rule_cuts_all_parts_at_the_first_end_in_any_part(model, stop_case, backend):
    need(backend, model)
    cond, ref = stop_case
    res = sample(model, cond, backend=backend)
    lengths = [t.shape[1] for t, _ in ref]
    assert res.lengths.tolist() == lengths and len(set(lengths)) > 1
    assert res.tokens.shape == (8, 6, max(lengths))
    for b, (tokens, _) in enumerate(ref):
        n = lengths[b]
        assert torch.equal(res.tokens[b, :, :n], tokens)
        assert torch.all(res.tokens[b, :, n:] == model.cfg.pad_id)
        assert not torch.any(res.tokens[b, :, :n] >= model.cfg.end_id)


@pytest.mark.parametrize("backend", BACKENDS)
def test_greedy_batch_of_three_equals_three_single_runs(model, backend):
    need(backend, model)
    cond = torch.randn(3, COND, generator=torch.Generator().manual_seed(5))
    batch = sample(model, cond, backend=backend)
    for b in range(3):
        one = sample(model, cond[b:b + 1], backend=backend)
        n = int(one.lengths[0])
        assert int(batch.lengths[b]) == n
        assert torch.equal(batch.tokens[b, :, :n], one.tokens[0])


def test_end_at_step_zero_gives_length_zero_tensors():
    m = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND)).eval()
    with torch.no_grad():                                 # head sees ones; only End's row is non-zero
        for part in m.parts.values():
            part.ln_f.weight.zero_()
            part.ln_f.bias.fill_(1.0)
            part.head.weight.zero_()
            part.head.weight[m.cfg.end_id] = 1.0
    res = sample(m, torch.randn(2, COND))
    assert res.tokens.shape == (2, 6, 0) and res.tokens.dtype == torch.long
    assert res.lengths.tolist() == [0, 0]
    ids = res.decode_ids(1)
    assert list(ids) == list(m.part_names) and ids["Root"].tolist() == [[OFFICIAL_EMPTY_CODE]]
    assert res.decode_ids(0, empty_code=None)["L_Arm"].shape == (1, 0)


def test_categorical_modes(model):
    cond = torch.randn(4, COND, generator=torch.Generator().manual_seed(3))
    a = sample(model, cond, greedy=False, generator=torch.Generator().manual_seed(7))
    b = sample(model, cond, greedy=False, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.lengths, b.lengths)
    top1 = sample(model, cond, greedy=False, top_k=1, generator=torch.Generator().manual_seed(1))
    greedy = sample(model, cond)
    assert torch.equal(top1.tokens, greedy.tokens)
    cold = sample(model, cond, greedy=False, temperature=1e-4, generator=torch.Generator().manual_seed(2))
    assert torch.equal(cold.tokens, greedy.tokens)
    fixed = sample(model, cond, greedy=False, max_tokens=7, min_tokens=7, generator=torch.Generator().manual_seed(4))
    assert fixed.tokens.shape == (4, 6, 7) and torch.all(fixed.lengths == 7)
    with pytest.raises(ValueError, match="max_tokens"):
        sample(model, cond, max_tokens=51)


@pytest.mark.parametrize("precision, backend", [("bf16", "torch"), ("int8", "torch"), ("bf16", "native")])
def test_reduced_precision_modes_leave_the_model_alone_and_stay_close(precision, backend):
    torch.manual_seed(3)
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND)).eval()  # official init
    need(backend, model, precision)
    cond = torch.randn(2, COND, generator=torch.Generator().manual_seed(9))
    plan = decode_plan(model, precision, backend)
    assert plan.backend == backend and plan.precision == precision
    assert model.parts["Root"].blocks[0].attn.qkv.weight.dtype == torch.float32
    res = sample(model, cond, max_tokens=5, min_tokens=5, precision=precision, return_logits=True, backend=backend)
    ref = sample(model, cond, max_tokens=5, min_tokens=5, return_logits=True, backend="torch")
    assert res.tokens.shape == (2, 6, 5) and res.logits.dtype == torch.float32
    assert float((res.logits[:, :, 0] - ref.logits[:, :, 0]).abs().max()) < 0.05 * float(ref.logits.abs().max())
    assert decode_plan(model, precision, backend) is plan              # cached while the weights are unchanged


@pytest.mark.parametrize("backend", BACKENDS)
def test_plan_is_rebuilt_when_weights_change(backend):
    m = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND)).eval()
    need(backend, m)
    cond = torch.randn(2, COND, generator=torch.Generator().manual_seed(2))
    before = sample(m, cond, max_tokens=4, min_tokens=4, return_logits=True, backend=backend).logits
    plan = decode_plan(m, backend=backend)
    with torch.no_grad():
        m.parts["L_Arm"].head.weight.mul_(3.0)                       # in place, like an optimiser step
    after = sample(m, cond, max_tokens=4, min_tokens=4, return_logits=True, backend=backend).logits
    assert decode_plan(m, backend=backend) is not plan
    assert not torch.allclose(before[:, 5], after[:, 5])
    with torch.no_grad():
        torch.testing.assert_close(after[:, :, 0], m(torch.zeros(2, 6, 0, dtype=torch.long), cond)[:, :, 0])
    with pytest.raises(ValueError, match="precision must be one of"):
        sample(m, cond, precision="fp8")


@pytest.mark.parametrize("draft, backend", [("int8", "torch"), ("bf16", "torch"), ("bf16", "native")])
@pytest.mark.parametrize("B, draft_tokens, min_tokens", [(1, 8, 0), (8, 4, 0), (3, 8, 50), (5, 1, 7)])
def test_draft_decoding_gives_the_tokens_and_logits_of_plain_greedy(model, draft, B, draft_tokens, min_tokens,
                                                                     backend):
    need(backend, model, draft)
    cond = torch.randn(B, COND, generator=torch.Generator().manual_seed(20 + B))
    ref = sample(model, cond, min_tokens=min_tokens, return_logits=True, backend=backend)
    got = sample(model, cond, min_tokens=min_tokens, return_logits=True, draft=draft, draft_tokens=draft_tokens,
                 backend=backend)
    assert torch.equal(got.tokens, ref.tokens) and torch.equal(got.lengths, ref.lengths)
    # verified in fp32 over several positions at once (M = draft_tokens rows per matmul instead of 1):
    # the same logits up to float32 rounding, 1e-5 of this sharp model's logit scale
    scale = float(ref.logits.abs().max())
    torch.testing.assert_close(got.logits, ref.logits, atol=1e-5 * scale, rtol=1e-5)


def test_draft_decoding_rejects_what_it_cannot_do(model):
    cond = torch.randn(1, COND)
    with pytest.raises(ValueError, match="greedy only"):
        sample(model, cond, greedy=False, draft="int8")
    with pytest.raises(ValueError, match="other than 'fp32'"):
        sample(model, cond, draft="fp32")
    model.train()
    try:
        with pytest.raises(ValueError, match="eval mode"):
            sample(model, cond, draft="int8")
    finally:
        model.eval()


@pytest.mark.parametrize("precision, backend", [("fp32", "torch"), ("bf16", "torch"), ("fp32", "native")])
def test_stacked_plan_equals_the_per_part_plan(model, precision, backend):
    """The stacked layout (one batched op per layer for all parts; torch ops or the native kernels)
    gives the per-part layout's greedy tokens, lengths (samples leave the batch at varied steps) and
    logits. (Native bf16 keeps float32 matmul outputs where torch rounds them to bfloat16, so its
    tokens are not torch bf16's: it is checked against fp32 above and in test_native.)"""
    need(backend, model, precision)
    cond = torch.randn(5, COND, generator=torch.Generator().manual_seed(7))
    stacked = sample(model, cond, precision=precision, return_logits=True, backend=backend)
    with per_part_layout():
        assert not decode_plan(model, precision, backend).stacked
        assert decode_plan(model, precision, backend).backend == "torch"    # (native is stacked only)
        per_part = sample(model, cond, precision=precision, return_logits=True, backend=backend)
    assert decode_plan(model, precision, backend).stacked
    assert len(set(stacked.lengths.tolist())) > 1
    # float32 rounding of a different summation order, relative to the logit scale (|logit| up to ~6
    # with these sharpened weights, 50 steps); bf16 rounds its matmul outputs to bfloat16
    scale = float(per_part.logits.abs().max())
    if precision == "fp32":
        assert torch.equal(stacked.tokens, per_part.tokens) and torch.equal(stacked.lengths, per_part.lengths)
        torch.testing.assert_close(stacked.logits, per_part.logits, atol=1e-5 * scale, rtol=0)
    else:
        # another summation order rounds to other bfloat16 values (2^-8 relative): on the AVX-512 machines the
        # two layouts agreed within 2e-3 of the scale; on an AVX2-only AMD EPYC by up to 5e-3 (0.03 at step 31 of
        # 50), and one sample of five took the other side of a near-tie (margin 0.003) at step 33. The
        # decisions up to a sample's first difference must be the same (tests/parco/decisions.py).
        assert_same_decisions(stacked, per_part, 8e-3 * scale, min_identical=4)


@pytest.mark.parametrize("precision, backend", [("bf16", "torch"), ("fp32", "native")])
def test_stacked_plan_builds_its_per_part_fallback_only_for_dropout_steps(model, precision, backend):
    """A stacked plan holds no per-part weight copies until a step with dropout needs them; that
    step (dropout ~0 here, torch ops per part) gives the stacked step's logits. (Native bf16 keeps
    float32 matmul outputs, torch bf16 rounds them: not comparable at this tolerance.)"""
    need(backend, model, precision)
    plan = decode_plan(model, precision, backend)
    assert plan.stacked and not plan._per_part_built and plan.backend == backend
    cond = torch.randn(2, COND, generator=torch.Generator().manual_seed(3))
    tok = torch.randint(0, 10, (2, model.cfg.n_parts, 1), generator=torch.Generator().manual_seed(4))
    outs = []
    for dropout in (0.0, 1e-12):
        cache = plan.new_cache(2)
        plan.step(None, cond, cache, 0, dropout=dropout)
        outs.append(plan.step(tok, None, cache, 1, dropout=dropout))
    assert plan._per_part_built
    scale = float(outs[0].abs().max())
    tol = 2e-3 * scale if precision == "bf16" else 1e-5 * scale     # bf16 outputs / float32 rounding, other order
    torch.testing.assert_close(outs[1], outs[0], atol=tol, rtol=0)
