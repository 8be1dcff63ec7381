"""The opt-in ``stop="mean"`` rule of ``parco.sampling.sample`` (the default ``"any"`` is the official rule)."""
from __future__ import annotations

import pytest
import torch

from parco.sampling import _choose_mean_stop, sample
from test_model_sampling import COND, model  # noqa: F401  (the sharp-logit tiny model fixture)

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _logits(end_logit: list[list[float]], codes: int = 5) -> torch.Tensor:
    """(B, P, codes+1) logits: codes 0..codes-1 with logit 0 except code 1 (logit 1), End last."""
    z = torch.zeros(len(end_logit), len(end_logit[0]), codes + 1)
    z[..., 1] = 1.0
    z[..., codes] = torch.tensor(end_logit)
    return z


def test_greedy_mean_rule_compares_mean_end_with_mean_best_code():
    end = 5
    # row 0: End is the argmax in one part only (any-rule would stop), its mean loses -> continue
    # row 1: End wins on the part average although it is not the argmax of every part -> stop
    z = _logits([[3.0, -9.0, -9.0], [6.0, 6.0, 0.0]])
    q = torch.softmax(z, -1)
    e = q[..., end].mean(1)
    best = q[..., :end].amax(-1).mean(1)
    assert bool(e[0] < best[0]) and bool(e[1] > best[1])     # the cases are what the comments say
    tok = _choose_mean_stop(z, True, None, 1.0, None, end)
    assert tok[0].tolist() == [1, 1, 1]                      # each part's best code, End never
    assert tok[1].tolist() == [end] * 3                      # all parts End together


def test_categorical_mean_rule_stops_with_the_mean_end_probability():
    end, n = 5, 20000
    z = _logits([[2.0, -1.0, 0.0]] * n)
    e = float(torch.softmax(z[0], -1)[:, end].mean())
    tok = _choose_mean_stop(z, False, None, 1.0, torch.Generator().manual_seed(0), end)
    stopped = (tok == end).all(1)
    assert torch.equal((tok == end).any(1), stopped)         # one decision per sample
    assert abs(float(stopped.float().mean()) - e) < 4 * (e * (1 - e) / n) ** 0.5
    kept = tok[~stopped]
    assert kept.numel() and bool((kept < end).all())
    # codes follow the End-free distribution: code 1 has e/(4+e) of the mass
    p1 = torch.e / (4 + torch.e)
    assert abs(float((kept == 1).float().mean()) - p1) < 0.02


def test_mean_rule_respects_top_k_and_min_tokens(model):
    end = 5
    z = _logits([[9.0, 9.0, 9.0]])                           # End dominates every part
    tok = _choose_mean_stop(z, False, 1, 1.0, torch.Generator().manual_seed(0), end)
    assert tok.tolist() == [[end] * 3]                       # top-1 keeps only End: e = 1
    cond = torch.randn(4, COND, generator=torch.Generator().manual_seed(3))
    res = sample(model, cond, greedy=False, stop="mean", max_tokens=9, min_tokens=9,
                 generator=torch.Generator().manual_seed(1))
    assert res.tokens.shape == (4, 6, 9) and torch.all(res.lengths == 9)
    assert not torch.any(res.tokens >= model.cfg.end_id)
    same = sample(model, cond, greedy=False, max_tokens=9, min_tokens=9, generator=torch.Generator().manual_seed(1))
    assert torch.equal(res.tokens, same.tokens)              # End masked throughout: the official rule's draws


def test_default_stop_is_the_official_rule_and_mean_is_reproducible(model):
    cond = torch.randn(6, COND, generator=torch.Generator().manual_seed(11))
    for greedy in (True, False):
        a = sample(model, cond, greedy=greedy, generator=torch.Generator().manual_seed(7))
        b = sample(model, cond, greedy=greedy, generator=torch.Generator().manual_seed(7), stop="any")
        assert torch.equal(a.tokens, b.tokens) and torch.equal(a.lengths, b.lengths)
    m1 = sample(model, cond, greedy=False, stop="mean", generator=torch.Generator().manual_seed(7))
    m2 = sample(model, cond, greedy=False, stop="mean", generator=torch.Generator().manual_seed(7))
    assert torch.equal(m1.tokens, m2.tokens) and torch.equal(m1.lengths, m2.lengths)
    for b in range(6):  # no End inside a sample, Pad after its length
        n = int(m1.lengths[b])
        assert not torch.any(m1.tokens[b, :, :n] >= model.cfg.end_id)
        assert torch.all(m1.tokens[b, :, n:] == model.cfg.pad_id)
    g = sample(model, cond, stop="mean")
    assert torch.all(g.lengths >= sample(model, cond).lengths)  # greedy: mean never stops before any


def test_mean_rule_rejects_unknown_values_and_draft(model):
    cond = torch.randn(1, COND)
    with pytest.raises(ValueError, match="stop"):
        sample(model, cond, stop="all")
    with pytest.raises(ValueError, match="stop"):
        sample(model, cond, stop="mean", draft="int8")
