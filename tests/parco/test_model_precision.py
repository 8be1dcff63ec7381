"""Reduced-precision and draft decoding on the trained embedded model; part-parallel threads.

The embedded default (parco/assets/default, trained) has greedy decisions whose top-2 logit
margin is as small as ~1e-3 on ordinary prompts, below what bf16 or int8 weights can
preserve (measured on the shipped checkpoints of sessions 6 and 7, 6 prompts x 50 steps, logit
scale ~22-25: bf16 error at most 0.13-0.20, int8 at most 1.1-1.4 with 99.9 % below 0.56-0.74;
the int8 flips came at fp32 margins up to 0.18 and 0.33; the session-21 default: int8 error at most 2.2,
99.9 % below 1.04, on a logit scale of 36, flips at margins up to 0.63, bf16 up to 0.02). Draft decoding
(a reduced-precision plan proposes, one fp32 pass verifies) keeps the fp32 greedy tokens exactly for any model;
the plain reduced-precision plans keep every greedy decision that is not a near-tie.
"""
from __future__ import annotations

import pytest
import torch

from parco import native
from parco.config import TransformerConfig
from parco.model_zoo import load_default
from parco.sampling import decode_plan, resolve_backend, sample
from parco.transformer import ParCoTransformer

from decisions import assert_same_decisions

PROMPTS = ["a person waves with the right hand", "a person walks forward and turns left", "someone jumps",
           "a person sits down", "a person throws a ball with the right hand", "a person bows"]


@pytest.fixture(scope="module")
def trained():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    model = load_default()
    cond = torch.cat([model.condition(p) for p in PROMPTS])
    yield model.transformer, cond
    torch.set_num_threads(n)


def need(backend, model, precision="fp32"):
    if backend == "native" and resolve_backend(model, precision, "native") != "native":
        pytest.skip(f"native decode kernels unavailable: {native.status()}")


@pytest.mark.parametrize("draft, backend", [("int8", "torch"), ("bf16", "torch"), ("bf16", "native")])
def test_draft_decoding_keeps_the_greedy_tokens_of_the_trained_model(trained, draft, backend):
    """Against the torch fp32 greedy tokens, whatever backend drafts and verifies."""
    model, cond = trained
    need(backend, model, draft)
    ref = sample(model, cond, backend="torch")
    assert len(set(ref.lengths.tolist())) > 1                      # the model stops on its own
    got = sample(model, cond, draft=draft, backend=backend)
    assert torch.equal(got.tokens, ref.tokens) and torch.equal(got.lengths, ref.lengths)
    for b in range(len(PROMPTS)):                                 # B = 1, the benchmark's case
        one = sample(model, cond[b:b + 1], draft=draft, backend=backend)
        assert torch.equal(one.tokens[0], ref.tokens[b, :, :int(ref.lengths[b])])


def test_native_fp32_gives_the_torch_greedy_tokens_of_the_trained_model(trained):
    model, cond = trained
    need("native", model)
    ref = sample(model, cond, backend="torch", return_logits=True)
    got = sample(model, cond, backend="native", return_logits=True)
    assert torch.equal(got.tokens, ref.tokens) and torch.equal(got.lengths, ref.lengths)
    torch.testing.assert_close(got.logits, ref.logits, atol=1e-5 * float(ref.logits.abs().max()), rtol=1e-5)


@pytest.mark.parametrize("precision, margin, backend", [("bf16", 0.25, "torch"), ("int8", 0.75, "torch"),
                                                        ("bf16", 0.25, "native")])
def test_reduced_precision_keeps_every_greedy_decision_that_is_not_a_near_tie(trained, precision, margin, backend):
    """Teacher-forced on the fp32 greedy sequence (50 steps, End masked): wherever the fp32
    top-2 logit margin is at least ``margin``, the reduced-precision argmax is the same."""
    model, cond = trained
    need(backend, model, precision)
    end = model.cfg.end_id
    ref = sample(model, cond, max_tokens=50, min_tokens=50, return_logits=True, backend="torch")
    plan = decode_plan(model, precision, backend)
    cache = plan.new_cache(cond.shape[0])
    with torch.no_grad():
        got = torch.cat([plan.step(None, cond, cache, 0)] +
                        [plan.step(ref.tokens[:, :, k:k + 1], None, cache, k + 1) for k in range(49)], 2)
    fp32 = ref.logits.clone()
    fp32[..., end] = got[..., end] = float("-inf")
    top2 = fp32.topk(2, dim=-1).values
    clear = (top2[..., 0] - top2[..., 1]) >= margin
    # not vacuous: most decisions are checked (the session-8 default: 73 % of 1 800 clear at 0.5, its int8
    # flips at fp32 margins up to 0.34, its largest int8 logit error 1.6 on a logit scale of 28; the session-21
    # default: 73 % clear at 0.5, 64 % at 0.75, int8 flips up to 0.63)
    assert int(clear.sum()) > 0.6 * clear.numel()
    assert torch.equal(got.argmax(-1)[clear], fp32.argmax(-1)[clear])


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_part_parallel_threads_give_the_single_thread_results(backend):
    torch.manual_seed(4)
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8)).eval()
    need(backend, model, "bf16")
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim >= 2:
                p.normal_(0.0, 0.3)
    cond = torch.randn(3, 8, generator=torch.Generator().manual_seed(1))
    n = torch.get_num_threads()
    try:
        results = {}
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            results[threads] = [sample(model, cond, return_logits=True, backend=backend),
                                sample(model, cond, return_logits=True, draft="int8", backend=backend),
                                sample(model, cond, return_logits=True, draft="bf16", backend=backend),
                                sample(model, cond, greedy=False, generator=torch.Generator().manual_seed(3),
                                       backend=backend)]
            assert torch.get_num_threads() == threads              # restored after sampling
        for threads in (2, 3):
            for a, b in zip(results[1], results[threads]):
                if backend == "native" or a.logits is None:   # native: bit-identical across thread splits
                    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.lengths, b.lengths)
                    if a.logits is not None:
                        assert torch.equal(a.logits, b.logits)
                else:
                    # torch ops on a slice of the parts instead of all six: bit-identical on the AVX-512
                    # machines of sessions 1-8; on an AVX2-only AMD EPYC the float32 logits differ in the
                    # last bits (up to 5e-7 here), the tokens not
                    assert_same_decisions(b, a, 1e-5 * float(a.logits.abs().max()), min_identical=len(cond))
    finally:
        torch.set_num_threads(n)
