"""Draw guidance (``parco.sampling.sample(draw_guidance=w)``, module doc "Draw guidance"): the top-k candidates of
the guided logits, weighed at scale ``w``. Checked against a full-recompute reference of both logits on the sampled
prefix at every step, and by the frequencies of many one-step draws; the resolved option: ``test_sampling_options``."""
from __future__ import annotations

import pytest
import torch

from parco.sampling import sample
from test_model_sampling import BACKENDS, COND, model, need  # noqa: F401  (model: the sharp-logit fixture)

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@torch.no_grad()
def expected_weights(model, tokens, cond, negative, s, w, m, k):
    """Per step of the prefix ``tokens (P, L)`` (one sample): the draw's logits by full recompute: guided
    ``u + s (c - u) + m (c - n)`` chooses the ``k`` candidates, ``u + w (c - u) + m (c - n)`` weighs them."""
    out = []
    for t in range(tokens.shape[1] + 1):
        seq = tokens[None, :, :t]
        c = model(seq, cond[None])[0, :, -1]
        u = model(seq, torch.zeros_like(cond)[None])[0, :, -1]
        n = model(seq, negative[None])[0, :, -1]
        guided, weights = u + s * (c - u) + m * (c - n), u + w * (c - u) + m * (c - n)
        kth = guided.topk(k, dim=-1).values[..., -1:]
        out.append(weights.masked_fill(guided < kth, float("-inf")))
    return torch.stack(out, 1)                                      # (P, L + 1, K + 1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_draw_weighs_the_guided_top_k_at_its_own_scale_at_every_step(model, backend):
    need(backend, model)
    g = torch.Generator().manual_seed(5)
    cond, negative = torch.randn(3, COND, generator=g), torch.randn(3, COND, generator=g)
    res = sample(model, cond, greedy=False, top_k=4, guidance=3.0, negative=negative, contrast=0.5,
                 draw_guidance=1.5, generator=torch.Generator().manual_seed(2), return_logits=True, backend=backend)
    assert int(res.lengths.max()) >= 3, "the case must run several steps"
    for b in range(3):
        n = int(res.lengths[b])
        ref = expected_weights(model, res.tokens[b, :, :n], cond[b], negative[b], 3.0, 1.5, 0.5, 4)
        steps = min(ref.shape[1], res.logits.shape[2])
        got = res.logits[b, :, :steps]
        finite = torch.isfinite(ref[:, :steps])
        assert torch.equal(torch.isfinite(got), finite)             # exactly the guided top 4 of every step
        assert bool((finite.sum(-1) == 4).all())
        torch.testing.assert_close(got[finite], ref[:, :steps][finite], atol=1e-4, rtol=1e-4)
        # every drawn code is one of the step's candidates
        for t in range(n):
            assert bool(finite[torch.arange(model.cfg.n_parts), t, res.tokens[b, :, t]].all())


def test_draws_follow_the_weights_not_the_guided_odds(model):
    """4 000 one-step draws of one condition: each part's code frequencies match the softmax of the draw's weights
    over the candidates (End masked), and differ from the guided odds."""
    cond = torch.randn(1, COND, generator=torch.Generator().manual_seed(8)).repeat(4000, 1)
    kw = dict(greedy=False, top_k=4, guidance=4.0, min_tokens=1, max_tokens=1, return_logits=True)
    drawn = sample(model, cond, draw_guidance=0.5, generator=torch.Generator().manual_seed(1), **kw)
    plain = sample(model, cond[:1], generator=torch.Generator().manual_seed(1), **kw)
    end = model.cfg.end_id
    weights, guided = drawn.logits[0, :, 0].clone(), plain.logits[0, :, 0].clone()
    weights[:, end] = guided[:, end] = float("-inf")
    kth = guided.topk(4, dim=-1).values[..., -1:]
    p_draw = torch.softmax(weights, -1)
    p_guided = torch.softmax(guided.masked_fill(guided < kth, float("-inf")), -1)
    freq = torch.stack([torch.bincount(drawn.tokens[:, p, 0], minlength=p_draw.shape[1])[:p_draw.shape[1]]
                        for p in range(model.cfg.n_parts)]).float() / 4000
    tv = 0.5 * (freq - p_draw).abs().sum(-1)
    assert bool((tv < 0.04).all()), tv
    assert float(0.5 * (p_draw - p_guided).abs().sum(-1).max()) > 0.1, "the case must tell the two odds apart"


def test_draw_tokens_weigh_the_first_tokens_only(model):
    """With ``draw_tokens=2`` steps 0-1 are the draw guidance's weights, every later step the plain guided logits
    (the full-recompute reference on the sampled prefix); 0 tokens is the plain draw bit for bit."""
    g = torch.Generator().manual_seed(12)
    cond = torch.randn(3, COND, generator=g)
    kw = dict(greedy=False, top_k=4, guidance=3.0, return_logits=True)
    res = sample(model, cond, draw_guidance=1.0, draw_tokens=2, generator=torch.Generator().manual_seed(2), **kw)
    assert int(res.lengths.max()) >= 4, "the case must run past the draw's tokens"
    for b in range(3):
        n = int(res.lengths[b])
        drawn = expected_weights(model, res.tokens[b, :, :n], cond[b], cond[b], 3.0, 1.0, 0.0, 4)
        plain = expected_weights(model, res.tokens[b, :, :n], cond[b], cond[b], 3.0, 3.0, 0.0, 4)
        steps = min(drawn.shape[1], res.logits.shape[2])
        for t in range(steps):
            ref = drawn[:, t] if t < 2 else plain[:, t]
            got = res.logits[b, :, t]
            if t >= 2:       # later steps return the guided logits themselves: compare the candidates' values
                got = got.masked_fill(~torch.isfinite(ref), float("-inf"))
            finite = torch.isfinite(ref)
            assert torch.equal(torch.isfinite(got), finite), (b, t)
            torch.testing.assert_close(got[finite], ref[finite], atol=1e-4, rtol=1e-4)
    a = sample(model, cond, generator=torch.Generator().manual_seed(3), **kw)
    z = sample(model, cond, draw_guidance=1.0, draw_tokens=0, generator=torch.Generator().manual_seed(3), **kw)
    assert torch.equal(a.tokens, z.tokens) and torch.equal(a.logits, z.logits)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="draw_tokens"):
            sample(model, cond, draw_guidance=1.0, draw_tokens=bad, **kw)


def test_the_guidance_scale_itself_is_the_plain_draw_bit_for_bit(model):
    cond = torch.randn(4, COND, generator=torch.Generator().manual_seed(6))
    kw = dict(greedy=False, top_k=5, guidance=2.5, return_logits=True)
    a = sample(model, cond, generator=torch.Generator().manual_seed(3), **kw)
    b = sample(model, cond, draw_guidance=2.5, generator=torch.Generator().manual_seed(3), **kw)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.lengths, b.lengths) and torch.equal(a.logits, b.logits)


def test_a_draw_scale_with_guidance_one_runs_the_null_condition_for_the_weights(model):
    cond = torch.randn(2, COND, generator=torch.Generator().manual_seed(9))
    res = sample(model, cond, greedy=False, top_k=3, draw_guidance=2.0, generator=torch.Generator().manual_seed(4),
                 min_tokens=1, max_tokens=1, return_logits=True)
    ref = expected_weights(model, res.tokens[0, :, :0], cond[0], cond[0], 1.0, 2.0, 0.0, 3)[:, 0]
    got = res.logits[0, :, 0]
    assert torch.equal(torch.isfinite(got), torch.isfinite(ref))
    torch.testing.assert_close(got[torch.isfinite(got)], ref[torch.isfinite(ref)], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("scale, guidance, kwargs", [
    (2.0, 3.0, dict(greedy=True, top_k=5)),                    # greedy decoding
    (2.0, 3.0, dict(greedy=False, top_k=None)),                # no candidates to weigh
    (2.0, 1.0, dict(greedy=False, top_k=5, draft="bf16")),     # draft decoding (guidance 1: the draft allows it)
    (-1.0, 3.0, dict(greedy=False, top_k=5)),                  # a scale below 0
])
def test_what_it_cannot_do_is_refused(model, scale, guidance, kwargs):
    with pytest.raises(ValueError, match="draw_guidance"):
        sample(model.eval(), torch.zeros(1, COND), guidance=guidance, draw_guidance=scale, **kwargs)
