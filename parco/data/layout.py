"""Readers for the HumanML3D / KIT-ML directory layout (numpy only, no torch).

Layout (``reference/parco.md`` §7)::

    ROOT/new_joint_vecs/NAME.npy   (T, D) features, D = 263 (HumanML3D) or 251 (KIT-ML)
    ROOT/texts/NAME.txt            lines ``caption#word/POS word/POS ...#start#end``
    ROOT/Mean.npy, ROOT/Std.npy    (D,) normalisation statistics
    ROOT/{train,val,test,all}.txt  one clip name per line

Every problem raises ``DatasetError`` naming the file (and the line for text files),
what was expected and what was found. ``start``/``end`` are seconds; both 0 (or NaN,
as in the official loader) mean the caption describes the whole clip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parco.errors import ParcoError
from parco.skeleton import skeleton_for

FEATURE_DIMS = {"humanml3d": 263, "kit": 251}
SPLITS = ("train", "val", "test", "train_val", "all")
MIRROR_PREFIX = "M"   # the HumanML3D convention: clip NAME's left-right mirror image is clip M + NAME


class DatasetError(ParcoError):
    """A dataset file is missing or malformed. Attributes: ``path`` and ``line`` (1-based, or None)."""

    def __init__(self, message: str, *, path=None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        super().__init__(message)


@dataclass(frozen=True)
class Caption:
    """One line of a ``texts/NAME.txt`` file."""

    caption: str
    tokens: tuple[str, ...]  # "word/POS"
    start: float  # [s]
    end: float  # [s]

    @property
    def whole_clip(self) -> bool:
        return self.start == 0.0 and self.end == 0.0


def feature_dim(dataset: str) -> int:
    if dataset not in FEATURE_DIMS:
        raise DatasetError(f"unknown dataset {dataset!r}; expected one of {', '.join(FEATURE_DIMS)}")
    return FEATURE_DIMS[dataset]


def dataset_fps(dataset: str) -> float:
    feature_dim(dataset)
    return skeleton_for(dataset).fps


def read_names(path) -> list[str]:
    """Clip names of a split file, in file order (blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: split file missing; expected one clip name per line "
                           f"(HumanML3D layout: train.txt, val.txt, test.txt; `parco corpus build DIR` writes one)",
                            path=path)
    names = []
    for i, raw in enumerate(path.read_text().splitlines(), 1):
        name = raw.strip()
        if not name:
            continue
        if "/" in name or "\\" in name or name.endswith(".npy"):
            raise DatasetError(f"{path}:{i}: bad clip name {raw!r}; expected a bare name such as '000021'",
                               path=path, line=i)
        names.append(name)
    return names


def parse_caption_line(line: str, path, lineno: int) -> Caption:
    """Parse ``caption#tokens#start#end``; ``DatasetError`` naming file and line otherwise."""
    fields = line.rstrip("\n").split("#")
    expected = "expected 'caption#word/POS ...#start#end'"
    if len(fields) < 4:  # the official loaders read fields 0..3 and ignore any further ones
        raise DatasetError(f"{path}:{lineno}: malformed caption line {line.strip()!r}: {len(fields)} '#'-separated "
                           f"fields, {expected}", path=path, line=lineno)
    caption, tokens, start, end = fields[:4]
    if not caption.strip():
        raise DatasetError(f"{path}:{lineno}: empty caption; {expected}", path=path, line=lineno)
    toks = tuple(tokens.split())
    bad = [t for t in toks if "/" not in t]
    if not toks or bad:
        raise DatasetError(f"{path}:{lineno}: tokens must be 'word/POS', got {bad[:3] or tokens!r}; {expected}",
                           path=path, line=lineno)
    try:
        f, t = float(start), float(end)
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: start/end {start!r}, {end!r} are not numbers (seconds); {expected}",
                           path=path, line=lineno) from None
    f = 0.0 if math.isnan(f) else f
    t = 0.0 if math.isnan(t) else t
    if f < 0 or t < 0 or (t < f):
        raise DatasetError(f"{path}:{lineno}: time range {f}..{t} s is not 0 <= start <= end", path=path, line=lineno)
    return Caption(caption.strip(), toks, f, t)


def read_texts(path) -> list[Caption]:
    """All captions of one ``texts/NAME.txt`` (blank lines skipped; at least one required)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: caption file missing; every listed clip needs texts/NAME.txt", path=path)
    out = [parse_caption_line(line, path, i) for i, line in enumerate(path.read_text().splitlines(), 1)
           if line.strip()]
    if not out:
        raise DatasetError(f"{path}: no captions; expected at least one 'caption#tokens#start#end' line", path=path)
    return out


def read_stats(root, dataset: str = "humanml3d") -> tuple[np.ndarray, np.ndarray]:
    """``Mean.npy`` and ``Std.npy`` of a dataset folder, (D,) float32 each; Std must be > 0."""
    root = Path(root)
    dim = feature_dim(dataset)
    out = []
    for fname in ("Mean.npy", "Std.npy"):
        path = root / fname
        if not path.is_file():
            raise DatasetError(f"{path}: missing; a {dataset} dataset folder needs Mean.npy and Std.npy "
                               f"(a corpus built by `parco corpus build` has them)", path=path)
        arr = _load_npy(path)
        if arr.shape != (dim,):
            raise DatasetError(f"{path}: shape {arr.shape}, expected ({dim},) for {dataset}", path=path)
        if not np.isfinite(arr).all():
            raise DatasetError(f"{path}: contains NaN/inf", path=path)
        out.append(arr.astype(np.float32))
    if (out[1] <= 0).any():
        raise DatasetError(f"{root / 'Std.npy'}: {int((out[1] <= 0).sum())} entries <= 0; z-scoring would divide "
                           f"by zero", path=root / "Std.npy")
    return out[0], out[1]


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DatasetError(f"{path}: not a readable .npy array ({exc})", path=path) from None


def read_motion(path, dim: int) -> np.ndarray:
    """One ``new_joint_vecs/NAME.npy``: (T, dim) float32, finite."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: motion file missing (the clip is listed in the split file)", path=path)
    arr = _load_npy(path)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DatasetError(f"{path}: shape {arr.shape}, expected (T, {dim})", path=path)
    if not np.isfinite(arr).all():
        raise DatasetError(f"{path}: contains NaN/inf", path=path)
    return arr.astype(np.float32, copy=False)
