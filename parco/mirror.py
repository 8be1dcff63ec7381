"""Mirror tables of paired part codebooks, for drawing two arms as mirror images (not in the paper).

ParCo draws each part's code on its own at every step. For a prompt whose arms should move as one
("waves both hands", "claps"), the two arm streams then pick their phase independently and drift apart:
on the embedded corpus the left and right wrists of such motions move as mirror images (``wrist_mirror_corr``,
median 0.99), the shipped model's without this coupling less closely (0.78; on the lateral axis alone 0.49 against
0.99), and those items held about half of its FID's mean term (docs/results.md, "Session 17").

The two arms have separate codebooks, so which left-arm code mirrors which right-arm code is learned from
data: every training clip ``NAME`` that has its mirror image ``M`` + ``NAME`` (the HumanML3D convention, which
``parco corpus build`` follows) is encoded from its first frame, and ``counts[i, j]`` counts the steps where the
clip's right arm has code ``i`` and its mirror's left arm code ``j`` (and the other way round). The table is
stored in the checkpoint's extra tensors under ``mirror.R_Arm.L_Arm`` (``parco train mirror``); the sampler's
kernel is its two conditional frequencies averaged, ``W = (C / row sums + C / column sums) / 2``
(``kernel``), and ``coupling`` builds the sampler's :class:`parco.sampling.Coupling` for the prompts that
``parco.text.arms_mirrored`` picks. Only the arms are paired: coupling the legs as well raised FID (walking
legs alternate).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from parco.data.layout import MIRROR_PREFIX   # clip NAME's mirror image is clip M + NAME
from parco.errors import ParcoError

PAIRS = (("R_Arm", "L_Arm"),)


def table_key(a: str, b: str) -> str:
    """The extra-tensor name of the (K, K) table of parts ``a`` -> ``b``."""
    return f"mirror.{a}.{b}"


def mirror_pairs(names) -> list[tuple[str, str]]:
    """``(NAME, M + NAME)`` for every clip name whose mirror image is also in ``names``."""
    have = set(names)
    return [(n, MIRROR_PREFIX + n) for n in sorted(have) if not n.startswith(MIRROR_PREFIX)
            and MIRROR_PREFIX + n in have]


def count_codes(codes: dict[str, np.ndarray], part_names, size: int) -> dict[str, np.ndarray]:
    """``{table_key: (size, size) int64}`` from ``{clip name: (P, L) code ids}`` encoded from frame 0: for each
    pair of ``PAIRS``, counts of (code of part a in a clip, code of part b in its mirror image) at the same step,
    both ways round."""
    part_names = list(part_names)
    out = {}
    for a, b in PAIRS:
        pa, pb = part_names.index(a), part_names.index(b)
        c = np.zeros((size, size), np.int64)
        for n, m in mirror_pairs(codes):
            x, y = codes[n], codes[m]
            if x.shape != y.shape:
                continue
            np.add.at(c, (x[pa], y[pb]), 1)
            np.add.at(c, (y[pa], x[pb]), 1)
        out[table_key(a, b)] = c
    return out


def kernel(counts) -> torch.Tensor:
    """(K, K) float32 kernel of a count table: the two conditional frequencies averaged (codes never seen: 0)."""
    c = torch.as_tensor(np.asarray(counts), dtype=torch.float64)
    w = 0.5 * (c / c.sum(1, keepdim=True).clamp(min=1) + c / c.sum(0, keepdim=True).clamp(min=1))
    return w.float()


def pairs_of(extra_tensors: dict, part_names) -> tuple:
    """The sampler's pairs ``(part index a, part index b, kernel)`` from a checkpoint's extra tensors (empty when it
    holds no table)."""
    part_names = list(part_names)
    return tuple((part_names.index(a), part_names.index(b), kernel(extra_tensors[table_key(a, b)]))
                 for a, b in PAIRS if table_key(a, b) in extra_tensors and a in part_names and b in part_names)


def coupling(pairs: tuple, texts, scale: float, repeat: int = 1):
    """The :class:`parco.sampling.Coupling` of ``texts`` (each ``repeat`` times, in order): the rows of the prompts
    ``parco.text.arms_mirrored`` picks; None when ``scale`` is 0 or no prompt is picked."""
    from parco.sampling import Coupling
    from parco.text import arms_mirrored

    rows = torch.tensor([arms_mirrored(t) for t in texts], dtype=torch.bool).repeat_interleave(repeat)
    if not scale or not bool(rows.any()):
        return None
    if not pairs:
        raise ParcoError("mirror coupling needs the checkpoint's mirror table (extra tensor "
                         f"{table_key(*PAIRS[0])}); build it with `parco train mirror --data DIR --checkpoint CKPT`, "
                         "or sample with --mirror-arms 0")
    return Coupling(rows, pairs, float(scale))


def wrist_mirror_corr(features: np.ndarray, dataset: str = "humanml3d") -> float:
    """How closely the two wrists move as mirror images in raw features ``(T, D)``: the correlation over time and
    axes of the left wrist's root-relative trajectory, lateral axis negated, with the right wrist's (each centred;
    1 = exact mirror images, about 0 = unrelated; NaN for a still or one-frame motion)."""
    from parco.feature_layout import layout
    from parco.skeleton import SMPL22

    if dataset != "humanml3d":
        raise ParcoError(f"wrist_mirror_corr reads SMPL-22 features (humanml3d), got {dataset!r}")
    lay = layout(dataset)
    f = np.asarray(features, np.float64)
    left = f[:, lay.ric_of(SMPL22.index("L_wrist"))] * np.array([-1.0, 1.0, 1.0])
    right = f[:, lay.ric_of(SMPL22.index("R_wrist"))]
    left, right = left - left.mean(0), right - right.mean(0)
    den = np.sqrt((left ** 2).sum() * (right ** 2).sum())
    return float((left * right).sum() / den) if den > 1e-12 else float("nan")


def build_table(data: str | Path, checkpoint: str | Path, out: str | Path | None = None, split: str = "train",
                progress: bool = True) -> dict:
    """Count the mirror table of ``checkpoint``'s VQ-VAE on the ``split`` clips of ``data`` that have their mirror
    image, and save the checkpoint with it in ``out`` (default: ``checkpoint`` itself). Returns a summary:
    ``{"pairs": clip pairs, "steps": counted steps, "agreement": share of steps whose left code is the most frequent
    one for its right code}``."""
    from parco.checkpoint import load_checkpoint, save_checkpoint, stored_half
    from parco.train.loop import progress as bar
    from parco.train.source import load_split
    from parco.train.tokenize import encode_clips

    ckpt = load_checkpoint(checkpoint)
    if ckpt.vqvae is None or ckpt.mean is None:
        raise ParcoError(f"{checkpoint}: a mirror table needs a checkpoint with a VQ-VAE and statistics")
    if not all(a in ckpt.vqvae.part_names and b in ckpt.vqvae.part_names for a, b in PAIRS):
        raise ParcoError(f"{checkpoint}: its VQ-VAE has parts {ckpt.vqvae.part_names}; a mirror table needs "
                         f"{', '.join(a + ' and ' + b for a, b in PAIRS)} (the six-part partition)")
    ds = load_split(data, split, min_frames=ckpt.vqvae.cfg.rate)
    by_name = {c.name: c.features for c in ds.clips}
    pairs = mirror_pairs(by_name)
    if not pairs:
        raise ParcoError(f"{data} ({split} split): no clip has its mirror image ({MIRROR_PREFIX}NAME); a mirror "
                         "table needs mirrored clips (HumanML3D and `parco corpus build` have them)")
    names = [n for p in pairs for n in p]
    with torch.no_grad():
        enc = encode_clips(ckpt.vqvae.eval(), [by_name[n] for n in names], [0] * len(names), ckpt.mean, ckpt.std,
                           ckpt.dataset, progress=bar(len(names), 0, progress, "mirror table"))
    tables = count_codes(dict(zip(names, enc)), ckpt.vqvae.part_names, ckpt.vqvae.cfg.codebook_size)
    for key, c in tables.items():
        ckpt.extra_tensors[key] = torch.from_numpy(c.astype(np.int32))
    ckpt.extra["mirror_table"] = {"data": str(data), "split": split, "clip_pairs": len(pairs)}
    save_checkpoint(out or checkpoint, ckpt, half=stored_half(checkpoint))   # stored as it was
    c = next(iter(tables.values()))
    return {"pairs": len(pairs), "steps": int(c.sum()) // 2,
            "agreement": float(c.max(1).sum() / max(c.sum(), 1))}


__all__ = ["PAIRS", "MIRROR_PREFIX", "table_key", "mirror_pairs", "count_codes", "kernel", "pairs_of", "coupling",
           "wrist_mirror_corr", "build_table"]
