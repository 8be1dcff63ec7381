"""A dataset in the HumanML3D folder layout, as the training stages read it.

The files are read by ``parco.data.layout`` (the one reader of the layout, §7: split files,
``texts/`` caption lines, ``Mean.npy``/``Std.npy``, ``new_joint_vecs/``), so training, the
datasets of ``parco.data`` and the evaluation read a folder the same way and report a bad
file with the same ``DatasetError``.  ``load_split`` returns the clips of one split with their
captions, in file order; names without a feature file are skipped, as the official loaders do.
The dataset kind ("humanml3d" for 263-d, "kit" for 251-d) is inferred from the feature width.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parco.data.layout import FEATURE_DIMS, Caption, DatasetError, dataset_fps, read_motion, read_names, \
    read_stats, read_texts

DIM_TO_DATASET = {dim: kind for kind, dim in FEATURE_DIMS.items()}


@dataclass
class Clip:
    name: str
    features: np.ndarray  # (T, D) float32, raw (not normalised)
    captions: list[Caption] = field(default_factory=list)


@dataclass
class Dataset:
    root: Path
    kind: str
    mean: np.ndarray  # (D,)
    std: np.ndarray   # (D,)
    clips: list[Clip]

    @property
    def fps(self) -> float:
        return dataset_fps(self.kind)


def _kind(root: Path) -> str:
    """The dataset kind from the width of ``Mean.npy``."""
    path = root / "Mean.npy"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a dataset folder needs Mean.npy and Std.npy "
                           f"(a corpus built by `parco corpus build` has them)", path=path)
    width = int(np.load(path, mmap_mode="r", allow_pickle=False).shape[-1])
    if width not in DIM_TO_DATASET:
        raise DatasetError(f"{path}: feature width {width} unknown; expected 263 (HumanML3D) or 251 (KIT)", path=path)
    return DIM_TO_DATASET[width]


def load_split(root: str | Path, split: str, *, min_frames: int = 1, max_frames: int | None = None,
               limit: int | None = None) -> Dataset:
    """Clips of ``split`` with min_frames <= T (< max_frames when given) and at least one caption."""
    root = Path(root)
    names = read_names(root / f"{split}.txt")
    kind = _kind(root)
    mean, std = read_stats(root, kind)
    clips = []
    for name in names[:limit] if limit else names:
        feat_path, text_path = root / "new_joint_vecs" / f"{name}.npy", root / "texts" / f"{name}.txt"
        if not feat_path.is_file():
            continue  # the official loaders skip names without features as well
        feats = read_motion(feat_path, FEATURE_DIMS[kind])
        if len(feats) < min_frames or (max_frames is not None and len(feats) >= max_frames):
            continue
        clips.append(Clip(name, feats, read_texts(text_path) if text_path.is_file() else []))
    if not clips:
        raise DatasetError(f"{root}: split {split!r} has no usable clips (frames >= {min_frames}"
                           + (f", < {max_frames}" if max_frames else "") + ")", path=root / f"{split}.txt")
    return Dataset(root, kind, mean, np.where(std < 1e-8, 1.0, std).astype(np.float32), clips)


def split_parts(x, dataset: str, partition: str = "six") -> dict:
    """(..., D) normalised features -> {part name: (..., C_p)} for the six parts or Up&Low."""
    from parco import feature_layout as fl

    parts = fl.split_parts(x, dataset) if partition == "six" else fl.split_uplow(x)
    return {getattr(k, "value", k): v for k, v in parts.items()}


def merge_parts(parts: dict, dataset: str, partition: str = "six"):
    from parco import feature_layout as fl

    return fl.merge_parts(parts, dataset) if partition == "six" else fl.merge_uplow(parts)
