"""The text-to-motion metrics of the T2M evaluation protocol (reference ``parco.md`` §6.3).

All functions work on evaluator embeddings (numpy arrays, one row per sample) and
are independent of which evaluator produced them:

* R-precision top-1/2/3 inside pools of 32 (one pool = one loader batch),
* MM-Dist ("matching score"): mean distance between a text and its own motion,
* FID: Fréchet distance between Gaussian fits (mean, ``np.cov``) of two sets,
  with ``scipy.linalg.sqrtm`` and the official guards (1e-6 added to the diagonals
  when the square root is not finite; imaginary parts above 1e-3 are an error),
* Diversity: mean distance between two independent draws of 300 samples,
* MModality: per text, mean distance between two independent draws of 10 of its
  30 generations, averaged over texts,
* ``summarise``: mean and 95 % half-interval ``1.96·std/√n`` (population std) over
  replications.

The reductions follow the official code: R-precision is the count of hits over all
pools divided by the number of samples, MM-Dist the sum of diagonal distances over
the number of samples. Randomness comes only from the ``rng`` argument.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from parco.errors import ParcoError

POOL_SIZE = 32          # R-precision pool = one evaluation batch (official drop_last loader)
TOP_K = 3               # R-precision reported at k = 1, 2, 3
DIVERSITY_PAIRS = 300   # official diversity_times
MMODALITY_GENERATIONS = 30  # generations per text for MModality
MMODALITY_PAIRS = 10    # official mm_num_times
FID_EPS = 1e-6          # diagonal offset when sqrtm is not finite
FID_IMAG_ATOL = 1e-3    # largest tolerated imaginary part of the diagonal of sqrtm


class MetricError(ParcoError):
    """Embeddings of the wrong shape or size for a metric, or a numerically failed FID."""


def _as_2d(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2:
        raise MetricError(f"{name} has shape {arr.shape}; expected (N, D) embeddings")
    return arr


def euclidean_distance_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) Euclidean distances between the rows of ``a`` (N, D) and ``b`` (M, D)."""
    a, b = _as_2d(a, "a"), _as_2d(b, "b")
    d2 = (a * a).sum(1)[:, None] - 2.0 * a @ b.T + (b * b).sum(1)[None, :]
    return np.sqrt(np.maximum(d2, 0.0))


def top_k_hits(text_emb: np.ndarray, motion_emb: np.ndarray, top_k: int = TOP_K) -> np.ndarray:
    """Hits at k = 1..top_k in one pool: row i hits at k when motion i ranks < k for text i.

    Returns an int array (top_k,) of hit counts (cumulative over ranks). Ties are
    broken by a stable sort, so among equal distances the lower index ranks first.
    """
    dist = euclidean_distance_matrix(text_emb, motion_emb)
    if dist.shape[0] != dist.shape[1]:
        raise MetricError(f"pool has {dist.shape[0]} texts and {dist.shape[1]} motions; expected equal")
    order = np.argsort(dist, axis=1, kind="stable")
    rank = np.argmax(order == np.arange(len(dist))[:, None], axis=1)   # (N,) 0-based rank of own motion
    return np.array([(rank < k).sum() for k in range(1, top_k + 1)], dtype=np.int64)


def r_precision(text_emb: np.ndarray, motion_emb: np.ndarray, pool_size: int = POOL_SIZE,
                top_k: int = TOP_K) -> np.ndarray:
    """R-precision top-1..top_k over consecutive pools of ``pool_size`` aligned pairs.

    Rows are (text i, motion i) pairs in loader order; N must be a multiple of the
    pool size (the official loader drops the last incomplete batch). Returns (top_k,).
    """
    t, m = _as_2d(text_emb, "text_emb"), _as_2d(motion_emb, "motion_emb")
    if t.shape != m.shape:
        raise MetricError(f"text embeddings {t.shape} and motion embeddings {m.shape} differ in shape")
    if len(t) == 0 or len(t) % pool_size:
        raise MetricError(f"{len(t)} pairs is not a positive multiple of the pool size {pool_size}")
    hits = sum(top_k_hits(t[i:i + pool_size], m[i:i + pool_size], top_k) for i in range(0, len(t), pool_size))
    return hits / len(t)


def matching_score(text_emb: np.ndarray, motion_emb: np.ndarray) -> float:
    """MM-Dist: mean Euclidean distance between each text and its own motion."""
    t, m = _as_2d(text_emb, "text_emb"), _as_2d(motion_emb, "motion_emb")
    if t.shape != m.shape:
        raise MetricError(f"text embeddings {t.shape} and motion embeddings {m.shape} differ in shape")
    return float(np.linalg.norm(t - m, axis=1).mean())


def gaussian_statistics(emb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D,) and covariance (D, D) of (N, D) embeddings (``np.cov``, unbiased, rows = samples)."""
    e = _as_2d(emb, "embeddings")
    if len(e) < 2:
        raise MetricError(f"FID needs at least 2 embeddings, got {len(e)}")
    return e.mean(axis=0), np.cov(e, rowvar=False)


def _frechet_terms(mu1, sigma1, mu2, sigma2, eps: float) -> tuple[float, float]:
    """``(|mu1 - mu2|², tr(S1) + tr(S2) - 2 tr(sqrtm(S1 S2)))`` with the official guards (``frechet_distance``)."""
    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    s1, s2 = np.atleast_2d(sigma1).astype(np.float64), np.atleast_2d(sigma2).astype(np.float64)
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (len(mu1), len(mu1)):
        raise MetricError(f"FID statistics disagree in shape: mu {mu1.shape}/{mu2.shape}, "
                          f"sigma {s1.shape}/{s2.shape}")
    diff = mu1 - mu2
    covmean = linalg.sqrtm(s1 @ s2)
    if not np.isfinite(covmean).all():
        offset = np.eye(len(mu1)) * eps
        covmean = linalg.sqrtm((s1 + offset) @ (s2 + offset))
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0.0, atol=FID_IMAG_ATOL):
            raise MetricError(f"FID: sqrtm has an imaginary component of {np.abs(covmean.imag).max():.3g} "
                              f"(> {FID_IMAG_ATOL}); the covariances are too ill-conditioned; use more samples")
        covmean = covmean.real
    return float(diff @ diff), float(np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray,
                     eps: float = FID_EPS) -> float:
    """Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2).

    ``|mu1 - mu2|² + tr(S1) + tr(S2) - 2 tr(sqrtm(S1 S2))``. When the matrix square
    root is not finite, ``eps`` is added to both diagonals and it is recomputed;
    imaginary parts of its diagonal above 1e-3 raise ``MetricError`` (smaller ones
    are dropped), as in the official implementation.
    """
    mean_term, cov_term = _frechet_terms(mu1, sigma1, mu2, sigma2, eps)
    return mean_term + cov_term


def fid(real_emb: np.ndarray, gen_emb: np.ndarray) -> float:
    """FID between two embedding sets (Gaussian fits of each)."""
    return frechet_distance(*gaussian_statistics(real_emb), *gaussian_statistics(gen_emb))


def fid_terms(real_emb: np.ndarray, gen_emb: np.ndarray) -> tuple[float, float]:
    """FID's two terms, a diagnostic whose sum is ``fid``: the mean shift ``|mu1 - mu2|²`` and the
    covariance term ``tr(S1) + tr(S2) - 2 tr(sqrtm(S1 S2))``."""
    return _frechet_terms(*gaussian_statistics(real_emb), *gaussian_statistics(gen_emb), FID_EPS)


def diversity(emb: np.ndarray, n_pairs: int = DIVERSITY_PAIRS, rng: np.random.Generator | None = None) -> float:
    """Mean distance between two independent draws of ``n_pairs`` rows (no repeats within a draw)."""
    e = _as_2d(emb, "embeddings")
    if len(e) < n_pairs:
        raise MetricError(f"diversity needs at least {n_pairs} embeddings, got {len(e)}")
    rng = np.random.default_rng() if rng is None else rng
    first = rng.choice(len(e), n_pairs, replace=False)
    second = rng.choice(len(e), n_pairs, replace=False)
    return float(np.linalg.norm(e[first] - e[second], axis=1).mean())


def multimodality(emb: np.ndarray, n_pairs: int = MMODALITY_PAIRS, rng: np.random.Generator | None = None) -> float:
    """MModality of (N_texts, N_generations, D) embeddings: mean pair distance over two draws.

    The two draws of ``n_pairs`` generation indices (no repeats within a draw) are
    shared by all texts, as in the official code.
    """
    e = np.asarray(emb, dtype=np.float64)
    if e.ndim != 3 or e.shape[1] <= n_pairs:
        raise MetricError(f"MModality embeddings have shape {e.shape}; expected (texts, generations > {n_pairs}, D)")
    rng = np.random.default_rng() if rng is None else rng
    first = rng.choice(e.shape[1], n_pairs, replace=False)
    second = rng.choice(e.shape[1], n_pairs, replace=False)
    return float(np.linalg.norm(e[:, first] - e[:, second], axis=2).mean())


@dataclass(frozen=True)
class Interval:
    """Mean and 95 % half-interval (1.96·std/√n, population std) over n replications."""

    mean: float
    conf: float
    n: int

    def to_dict(self) -> dict:
        return {"mean": self.mean, "conf95": self.conf, "n": self.n}

    def __format__(self, spec: str) -> str:
        spec = spec or ".3f"
        return f"{self.mean:{spec}}±{self.conf:{spec}}"


def summarise(values) -> Interval:
    """Mean ± 1.96·std/√n over replications (``np.std`` with ddof 0, as the official code)."""
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        raise MetricError("no replications to summarise")
    return Interval(float(v.mean()), float(1.96 * v.std() / np.sqrt(v.size)), int(v.size))
