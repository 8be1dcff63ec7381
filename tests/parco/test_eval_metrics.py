"""Metrics of the T2M protocol against hand computations and closed forms."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg

from parco.eval import metrics as M


def test_distance_matrix_matches_pairwise_loop():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 4)), rng.normal(size=(7, 4))
    ref = np.array([[np.linalg.norm(x - y) for y in b] for x in a])
    np.testing.assert_allclose(M.euclidean_distance_matrix(a, b), ref, atol=1e-12)


def test_r_precision_perfect_and_known_ranks():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(64, 8)) * 10
    np.testing.assert_allclose(M.r_precision(m, m), [1.0, 1.0, 1.0])
    # Hand-made pool of 3 on a line: text i sits at t_i, motions at 0, 1, 2.
    motions = np.array([[0.0], [1.0], [2.0]])
    texts = np.array([[0.1], [1.9], [1.1]])  # own motion ranks: 0 (hit@1), 1 (hit@2), 1 (hit@2)
    assert M.top_k_hits(texts, motions).tolist() == [1, 3, 3]
    assert M.r_precision(texts, motions, pool_size=3).tolist() == pytest.approx([1 / 3, 1.0, 1.0])


def test_r_precision_random_is_near_chance():
    rng = np.random.default_rng(2)
    t, m = rng.normal(size=(32 * 40, 16)), rng.normal(size=(32 * 40, 16))
    top = M.r_precision(t, m)
    np.testing.assert_allclose(top, [1 / 32, 2 / 32, 3 / 32], atol=0.02)


def test_r_precision_rejects_incomplete_pool():
    with pytest.raises(M.MetricError, match="multiple of the pool size"):
        M.r_precision(np.zeros((33, 2)), np.zeros((33, 2)))


def test_matching_score_is_mean_diagonal_distance():
    t = np.array([[0.0, 0.0], [1.0, 1.0]])
    m = np.array([[3.0, 4.0], [1.0, 2.0]])
    assert M.matching_score(t, m) == pytest.approx((5.0 + 1.0) / 2)


def test_fid_identical_sets_is_zero():
    x = np.random.default_rng(3).normal(size=(500, 6))
    assert M.fid(x, x) == pytest.approx(0.0, abs=1e-8)


def test_fid_matches_closed_form_for_gaussians():
    # N(mu1, a²I) vs N(mu2, b²I): |mu1-mu2|² + d (a - b)²
    d, mu1, mu2 = 4, np.zeros(4), np.array([1.0, -2.0, 0.5, 0.0])
    s1, s2 = 4.0 * np.eye(d), 0.25 * np.eye(d)
    expected = mu2 @ mu2 + d * (2.0 - 0.5) ** 2
    assert M.frechet_distance(mu1, s1, mu2, s2) == pytest.approx(expected, rel=1e-10)
    # general covariances against the formula with an explicit sqrtm
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(d, d)), rng.normal(size=(d, d))
    c1, c2 = a @ a.T + np.eye(d), b @ b.T + np.eye(d)
    ref = mu2 @ mu2 + np.trace(c1 + c2 - 2 * linalg.sqrtm(c1 @ c2).real)
    assert M.frechet_distance(mu1, c1, mu2, c2) == pytest.approx(ref, rel=1e-9)


def test_fid_of_sampled_shifted_gaussians_converges():
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(20000, 3)), rng.normal(size=(20000, 3)) + 2.0
    assert M.fid(x, y) == pytest.approx(12.0, rel=0.03)


def test_fid_terms_split_the_mean_shift_from_the_covariance_mismatch():
    rng = np.random.default_rng(8)
    x = rng.normal(size=(4000, 3))
    shifted, widened = x + np.array([1.0, 0.0, -1.0]), 2.0 * rng.normal(size=(4000, 3))
    mean_term, cov_term = M.fid_terms(x, shifted)          # a pure shift: |d|² = 2, covariances alike
    assert mean_term == pytest.approx(2.0, rel=1e-9) and cov_term == pytest.approx(0.0, abs=1e-8)
    mean_term, cov_term = M.fid_terms(x, widened)           # a pure scale: N(0, I) vs N(0, 4I) -> 3 (2 - 1)²
    assert mean_term < 0.01 and cov_term == pytest.approx(3.0, rel=0.05)
    for y in (shifted, widened):
        assert sum(M.fid_terms(x, y)) == pytest.approx(M.fid(x, y), rel=1e-12)


def test_fid_singular_covariance_uses_guard():
    # rank-deficient covariances (fewer samples than dims) still give a finite real number
    rng = np.random.default_rng(6)
    x, y = rng.normal(size=(5, 10)), rng.normal(size=(5, 10))
    value = M.fid(x, y)
    assert np.isfinite(value) and value > 0


def test_diversity_of_known_points():
    # Two clusters 3 apart: pairs drawn independently land in different clusters half the time.
    pts = np.zeros((1000, 2))
    pts[500:, 0] = 3.0
    rng = np.random.default_rng(7)
    vals = [M.diversity(pts, 300, rng) for _ in range(50)]
    assert np.mean(vals) == pytest.approx(1.5, abs=0.05)
    assert M.diversity(np.ones((400, 3)), 300, rng) == 0.0
    with pytest.raises(M.MetricError, match="at least 300"):
        M.diversity(np.zeros((299, 2)))


def test_multimodality_of_known_points():
    # text 0's generations all equal (0); text 1's generations alternate in two points 2 apart
    emb = np.zeros((2, 30, 1))
    emb[1, ::2, 0] = 2.0
    rng = np.random.default_rng(8)
    vals = [M.multimodality(emb, 10, rng) for _ in range(400)]
    # per pair of text 1: P(different parity) ~ 1/2, distance 2 -> mean 1; averaged with text 0 -> 0.5
    assert np.mean(vals) == pytest.approx(0.5, abs=0.03)


def test_summarise_uses_population_std():
    s = M.summarise([1.0, 2.0, 3.0, 4.0])
    assert s.mean == 2.5 and s.n == 4
    assert s.conf == pytest.approx(1.96 * np.std([1, 2, 3, 4]) / 2)
    assert format(s, ".2f") == "2.50±1.10"
