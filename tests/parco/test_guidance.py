"""Classifier-free guidance: the sampler against the full-recompute reference of ``u + s (c - u)``
(``test_model_sampling.reference``) and its refused scales; who may use a scale other than 1 and the embedded
model's recommended scale: ``test_sampling_options``."""
from __future__ import annotations

import pytest
import torch

from parco.model_zoo import PromptError, Sampling
from parco.sampling import sample
from test_model_sampling import BACKENDS, COND, model, need, reference  # noqa: F401  (model: the sharp-logit fixture)

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.parametrize("backend", BACKENDS)
def test_guided_greedy_equals_the_two_pass_reference_per_sample(model, backend):
    need(backend, model)
    cond = torch.randn(4, COND, generator=torch.Generator().manual_seed(11))
    res = sample(model, cond, guidance=2.5, return_logits=True, backend=backend)
    ref = reference(model, cond, guidance=2.5)
    assert len({int(n) for n in res.lengths}) > 1, "the case must retire rows at different steps"
    for b, (tokens, logits) in enumerate(ref):
        n = int(res.lengths[b])
        assert n == tokens.shape[1]
        assert torch.equal(res.tokens[b, :, :n], tokens)
        # each pass is within 1e-5 of the reference (test_model_sampling); s c - (s - 1) u scales that by 2s - 1 = 4
        torch.testing.assert_close(res.logits[b, :, :logits.shape[1]], logits, atol=4e-5, rtol=1e-4)


def test_scale_one_is_the_plain_sampler_and_zero_is_the_null_condition(model):
    cond = torch.randn(3, COND, generator=torch.Generator().manual_seed(3))
    plain = sample(model, cond, return_logits=True)
    one = sample(model, cond, guidance=1.0, return_logits=True)
    assert torch.equal(plain.tokens, one.tokens) and torch.equal(plain.logits, one.logits)
    zero = sample(model, cond, guidance=0.0)
    null = sample(model, torch.zeros_like(cond))
    assert torch.equal(zero.tokens, null.tokens) and torch.equal(zero.lengths, null.lengths)


def test_guided_categorical_sampling_is_reproducible(model):
    cond = torch.randn(2, COND, generator=torch.Generator().manual_seed(4))
    a = sample(model, cond, greedy=False, guidance=2.0, generator=torch.Generator().manual_seed(9))
    b = sample(model, cond, greedy=False, guidance=2.0, generator=torch.Generator().manual_seed(9))
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.lengths, b.lengths)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_bad_scales_are_refused(model, bad):
    cond = torch.zeros(1, COND)
    with pytest.raises(ValueError, match="guidance"):
        sample(model, cond, guidance=bad)
    with pytest.raises(PromptError, match="--guidance"):
        Sampling(guidance=bad)
    with pytest.raises(ValueError, match="guidance"):
        sample(model.eval(), cond, guidance=2.0, draft="bf16")
