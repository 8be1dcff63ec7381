"""Draft decoding on the native int8 plan: the fp32 greedy tokens and logits whatever the draft
proposes, the round counts of ``draft_stats``, and the trained embedded model's greedy tokens."""
from __future__ import annotations

import pytest
import torch

from parco import native
from parco.config import TransformerConfig
from parco.model_zoo import load_default
from parco.sampling import decode_plan, draft_stats, resolve_backend, sample
from parco.transformer import ParCoTransformer

COND = 16


def need_native_int8(model):
    if resolve_backend(model, "int8", "native") != "native":
        pytest.skip(f"native int8 kernels unavailable: {native.status()}")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND)).eval()


@pytest.mark.parametrize("B, draft_tokens, min_tokens", [(1, 8, 0), (1, 50, 50), (4, 3, 0), (3, 16, 50)])
def test_native_int8_draft_gives_the_tokens_and_logits_of_plain_fp32_greedy(model, B, draft_tokens, min_tokens):
    need_native_int8(model)
    assert decode_plan(model, "int8", "native").backend == "native"
    cond = torch.randn(B, COND, generator=torch.Generator().manual_seed(40 + B))
    ref = sample(model, cond, min_tokens=min_tokens, return_logits=True, backend="torch")
    got = sample(model, cond, min_tokens=min_tokens, return_logits=True, draft="int8", draft_tokens=draft_tokens,
                 backend="native")
    assert torch.equal(got.tokens, ref.tokens) and torch.equal(got.lengths, ref.lengths)
    torch.testing.assert_close(got.logits, ref.logits, atol=1e-5 * float(ref.logits.abs().max()), rtol=1e-5)


def test_native_int8_plan_is_close_to_fp32_and_its_rows_are_independent(model):
    """Per-row activation scales: a row's int8 logits do not depend on its batch mates beyond float32
    rounding (the fp32 condition projection's matmul differs with the batch size)."""
    need_native_int8(model)
    cond = torch.randn(3, COND, generator=torch.Generator().manual_seed(7))
    both = sample(model, cond, max_tokens=6, min_tokens=6, precision="int8", return_logits=True, backend="native")
    ref = sample(model, cond, max_tokens=6, min_tokens=6, return_logits=True, backend="torch")
    err = float((both.logits[:, :, 0] - ref.logits[:, :, 0]).abs().max())
    assert 0 < err < 0.05 * float(ref.logits.abs().max())            # an approximation, a close one
    for b in range(3):
        one = sample(model, cond[b:b + 1], max_tokens=6, min_tokens=6, precision="int8", return_logits=True,
                     backend="native")
        assert torch.equal(one.tokens, both.tokens[b:b + 1])
        torch.testing.assert_close(one.logits, both.logits[b:b + 1], atol=1e-5 * float(ref.logits.abs().max()),
                                   rtol=1e-5)


@pytest.mark.parametrize("draft, backend", [("int8", "native"), ("bf16", "torch")])
def test_draft_stats_count_the_rounds_and_the_accepted_tokens(model, draft, backend):
    """With End masked every sample has L tokens: every round (the first one from the condition)
    decides its accepted proposals plus at most one verified correction."""
    if backend == "native":
        need_native_int8(model)
    L, k = 30, 8
    cond = torch.randn(1, COND, generator=torch.Generator().manual_seed(3))
    with draft_stats() as st:
        sample(model, cond, max_tokens=L, min_tokens=L, draft=draft, draft_tokens=k, backend=backend)
    assert st["rounds"] >= -(-L // k) and st["accepted"] <= st["proposed"] <= k * st["rounds"]
    assert L - st["rounds"] <= st["accepted"] <= L
    with draft_stats() as again:
        sample(model, cond, max_tokens=L, min_tokens=L, backend=backend)
    assert again == {"rounds": 0, "proposed": 0, "accepted": 0}       # plain sampling has no rounds


def test_native_int8_draft_keeps_the_greedy_tokens_of_the_trained_model():
    """The trained embedded model (near-tie margins ~1e-3 that int8 weights cannot keep): the int8
    draft's tokens are the fp32 greedy ones anyway (benchmarks/draft_trained.py: 300 prompts)."""
    m = load_default()
    tr = m.transformer
    need_native_int8(tr)
    prompts = ["a person waves with the right hand", "a person walks forward and turns left", "someone jumps",
               "a person sits down", "a person throws a ball with the right hand", "a person bows"]
    cond = torch.cat([m.condition(p) for p in prompts])
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref = sample(tr, cond, backend="torch")
        for b in range(len(prompts)):
            with draft_stats() as st:
                got = sample(tr, cond[b:b + 1], draft="int8", draft_tokens=16, backend="native")
            assert torch.equal(got.tokens, ref.tokens[b:b + 1, :, :int(got.lengths[0])])
            assert torch.equal(got.lengths, ref.lengths[b:b + 1])
            assert st["accepted"] <= st["proposed"]
    finally:
        torch.set_num_threads(n)


def test_int8_wider_than_the_native_sums_hold_runs_on_torch(model, caplog):
    """A matmul input over ``native.I8_MAX_K`` (here the MLP's, ff_mult * d_model = 4 160) would overflow the
    native int32 sums: that model's int8 plans and drafts run on torch (one warning), with fp32-exact drafts."""
    need_native_int8(model)
    torch.manual_seed(1)
    wide = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=COND, ff_mult=130)).eval()
    assert 32 * 130 > native.I8_MAX_K
    with caplog.at_level("WARNING"):
        assert resolve_backend(wide, "int8") == "torch"
        assert resolve_backend(wide, "int8") == "torch"
    said = [r.getMessage() for r in caplog.records if "int8 sampling uses the torch path" in r.getMessage()]
    assert len(said) <= 1 and all("4096" in m for m in said)          # once per process (an earlier test may have)
    assert resolve_backend(wide, "fp32") == "native"                 # fp32 sums have no such limit
    cond = torch.randn(2, COND, generator=torch.Generator().manual_seed(2))
    ref = sample(wide, cond, max_tokens=6, min_tokens=6)
    got = sample(wide, cond, max_tokens=6, min_tokens=6, draft="int8")
    assert torch.equal(got.tokens, ref.tokens)
    assert sample(wide, cond, max_tokens=6, min_tokens=6, precision="int8").tokens.shape == ref.tokens.shape
