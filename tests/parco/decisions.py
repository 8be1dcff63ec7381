"""Comparing two greedy decodes of one model that differ only in float rounding.

Two decodes (another layout, thread split or precision path) round differently in the last bits, and
on some CPUs (an AVX2-only AMD EPYC, unlike the AVX-512 machines) torch's kernels do so for different
batch shapes too. A near-tie (top-2 logit margin within the rounding tolerance) may then pick the
other token, and after it the sample's parts see other tokens, so nothing later is comparable. What
must hold: every decision before a sample's first difference is the same with logits within ``tol``,
and that first difference is a near-tie in at least one of the two decodes.
"""
from __future__ import annotations

import torch


def assert_same_decisions(got, ref, tol: float, *, min_identical: int) -> None:
    """``got`` and ``ref`` are ``SampleResult``s with logits (B, P, L, V); ``min_identical`` samples
    (at least) must agree on every token and on their lengths, so the check is not vacuous."""
    assert got.tokens.shape == ref.tokens.shape
    identical = 0
    for b in range(ref.tokens.shape[0]):
        differs = (got.tokens[b] != ref.tokens[b]).any(dim=0).nonzero()
        first = int(differs[0]) if len(differs) else ref.tokens.shape[2]
        torch.testing.assert_close(got.logits[b, :, :first], ref.logits[b, :, :first], atol=tol, rtol=0)
        if first == ref.tokens.shape[2]:
            assert int(got.lengths[b]) == int(ref.lengths[b])
            identical += 1
            continue
        margins = []
        for res in (got, ref):
            top2 = res.logits[b, :, first].topk(2, dim=-1).values
            margins.append(top2[:, 0] - top2[:, 1])
        flipped = got.tokens[b, :, first] != ref.tokens[b, :, first]
        smallest = float(torch.minimum(*margins)[flipped].min())
        assert smallest <= 2 * tol, f"sample {b}: step {first} changed a clear decision (margin {smallest:.4f})"
    assert identical >= min_identical, f"only {identical} samples decoded identically"
