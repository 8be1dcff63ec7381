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


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("guidance", [1.0, 2.5])
def test_side_contrast_equals_the_reference_per_sample(model, guidance, backend):
    """``u + s (c - u) + m (c - n)`` with a negative condition per sample, against the full recompute."""
    need(backend, model)
    g = torch.Generator().manual_seed(12)
    cond, negative = torch.randn(4, COND, generator=g), torch.randn(4, COND, generator=g)
    res = sample(model, cond, guidance=guidance, negative=negative, contrast=0.7, return_logits=True, backend=backend)
    ref = reference(model, cond, guidance=guidance, negative=negative, contrast=0.7)
    plain = sample(model, cond, guidance=guidance, backend=backend)
    assert not torch.equal(plain.tokens, res.tokens) or not torch.equal(plain.lengths, res.lengths)
    for b, (tokens, logits) in enumerate(ref):
        n = int(res.lengths[b])
        assert n == tokens.shape[1] and torch.equal(res.tokens[b, :, :n], tokens)
        torch.testing.assert_close(res.logits[b, :, :logits.shape[1]], logits, atol=8e-5, rtol=1e-4)


def test_contrast_zero_or_a_negative_equal_to_the_condition_changes_nothing(model):
    cond = torch.randn(3, COND, generator=torch.Generator().manual_seed(13))
    plain = sample(model, cond, guidance=2.0, return_logits=True)
    off = sample(model, cond, guidance=2.0, negative=torch.randn(3, COND), contrast=0.0, return_logits=True)
    assert torch.equal(plain.tokens, off.tokens) and torch.equal(plain.logits, off.logits)
    same = sample(model, cond, guidance=2.0, negative=cond.clone(), contrast=1.5, return_logits=True)
    assert torch.equal(plain.tokens, same.tokens) and torch.equal(same.logits, plain.logits)   # no extra rows run
    neg = cond.clone()
    neg[0] += 1.0                        # one row differs: the others' negatives still add nothing
    mixed = sample(model, cond, guidance=2.0, negative=neg, contrast=1.5, return_logits=True)
    for b in (1, 2):
        n = int(plain.lengths[b])
        assert int(mixed.lengths[b]) == n and torch.equal(mixed.tokens[b, :, :n], plain.tokens[b, :, :n])
        # the passes differ by float32 rounding only (another batch size); u + s (c - u) + m (c - n) scales that by
        # 2s - 1 + 2m = 6
        torch.testing.assert_close(mixed.logits[b, :, :n + 1], plain.logits[b, :, :n + 1], atol=6e-5, rtol=1e-4)


@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf")])
def test_bad_contrast_scales_are_refused(model, bad):
    cond = torch.zeros(1, COND)
    with pytest.raises(ValueError, match="contrast"):
        sample(model, cond, negative=cond, contrast=bad)
    with pytest.raises(PromptError, match="--side-contrast"):
        Sampling(contrast=bad)
    with pytest.raises(ValueError, match="negative condition"):
        sample(model, cond, contrast=1.0)                        # a contrast needs its negative
    with pytest.raises(ValueError, match="shape of cond"):
        sample(model, cond, negative=torch.zeros(2, COND), contrast=1.0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("guidance", [1.0, 2.0])
def test_a_batch_mixing_rows_with_and_without_a_negative_equals_the_reference(model, guidance, backend):
    """The sampler runs negative rows for samples 1 and 3 only; every sample, with or without one, still decides
    as the full recompute while rows retire at different steps."""
    need(backend, model)
    g = torch.Generator().manual_seed(14)
    cond = torch.randn(5, COND, generator=g)
    negative = cond.clone()
    negative[[1, 3]] = torch.randn(2, COND, generator=g)
    res = sample(model, cond, guidance=guidance, negative=negative, contrast=1.2, return_logits=True, backend=backend)
    ref = reference(model, cond, guidance=guidance, negative=negative, contrast=1.2)
    assert len({int(n) for n in res.lengths}) > 1, "the case must retire rows at different steps"
    for b, (tokens, logits) in enumerate(ref):
        n = int(res.lengths[b])
        assert n == tokens.shape[1] and torch.equal(res.tokens[b, :, :n], tokens)
        torch.testing.assert_close(res.logits[b, :, :logits.shape[1]], logits, atol=8e-5, rtol=1e-4)
