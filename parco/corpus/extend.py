"""``parco corpus extend BASE EXTRA OUT``: BASE's corpus with EXTRA's train clips added to its train split.

More training data for a model that is still evaluated on BASE's val and test splits (and with BASE's
part classifier and evaluator). OUT keeps BASE's ``val.txt`` and ``test.txt``, its ``Mean.npy`` /
``Std.npy`` (BASE's train statistics, so a VQ-VAE trained on BASE normalises as before) and its
``heldout.json``. EXTRA's train clips are added under new names: the leading ``0`` of their six-digit
number becomes ``tag`` (1-9; mirrors keep their ``M``), so ``000123`` -> ``100123``, ``M000123`` ->
``M100123``. Files are hard-linked where the file system allows, else copied.

Refused, with nothing written: an EXTRA train clip showing one of BASE's held-out compositions (BASE's
test would no longer be held out), a name that would collide, a BASE or EXTRA that is no complete
corpus, an OUT that is not empty.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

from parco.corpus.build import CorpusError, write_split_lists
from parco.data.layout import read_names

SUBDIRS = (("new_joints", ".npy"), ("new_joint_vecs", ".npy"), ("texts", ".txt"), ("labels", ".json"))
_NAME = re.compile(r"(M?)0(\d{5})")


def _manifest(root: Path, what: str) -> dict:
    try:
        return json.loads((root / "corpus.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        raise CorpusError(f"{root}: {what} is no complete corpus (corpus.json missing or unreadable); "
                          "build it with `parco corpus build`") from None


def renamed(name: str, tag: int) -> str:
    m = _NAME.fullmatch(name)
    if m is None:
        raise CorpusError(f"clip name {name!r} is not a six-digit corpus name starting with 0; cannot tag it")
    return f"{m.group(1)}{tag}{m.group(2)}"


def _place(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def extend_corpus(base, extra, out, *, tag: int = 1, log=print) -> dict:
    """Write OUT (see the module docstring); returns its manifest."""
    from parco.eval.part_control import heldout_pairs, is_heldout
    from parco.eval.part_labels import load_labels

    base, extra, out = Path(base), Path(extra), Path(out)
    if not 1 <= tag <= 9:
        raise CorpusError(f"--tag must be a digit 1-9, got {tag}")
    base_manifest, extra_manifest = _manifest(base, "BASE"), _manifest(extra, "EXTRA")
    if out.exists() and any(out.iterdir()):
        raise CorpusError(f"{out}: not empty; choose an empty or new folder")
    splits = {s: read_names(base / f"{s}.txt") for s in ("train", "val", "test")}
    added = {renamed(n, tag): n for n in read_names(extra / "train.txt")}
    clash = sorted(set(added) & {n for v in splits.values() for n in v})
    if clash:
        raise CorpusError(f"EXTRA's tagged names collide with BASE's ({', '.join(clash[:3])}, ...); pass another --tag")
    pairs = heldout_pairs(base)
    shows = [n for n in added.values() if is_heldout(load_labels(extra / "labels" / f"{n}.json"), pairs)]
    if shows:
        raise CorpusError(f"{extra}: train clips {', '.join(shows[:3])} show a held-out composition of BASE; "
                          "BASE's test would no longer be held out")
    for sub, _ in SUBDIRS:
        (out / sub).mkdir(parents=True, exist_ok=True)
    for names, root, name_of in ((splits["train"] + splits["val"] + splits["test"], base, lambda n: n),
                                 (list(added), extra, added.get)):
        for n in names:
            for sub, ext in SUBDIRS:
                src = root / sub / f"{name_of(n)}{ext}"
                if src.is_file():
                    _place(src, out / sub / f"{n}{ext}")
    lists = {"train": splits["train"] + list(added), "val": splits["val"], "test": splits["test"]}
    write_split_lists(out, lists, lists["train"] + lists["val"] + lists["test"])
    for f in ("Mean.npy", "Std.npy", "heldout.json"):
        if (base / f).is_file():
            shutil.copy2(base / f, out / f)
    manifest = {"schema": base_manifest.get("schema", "ParcoCorpus/1"), "config": base_manifest.get("config"),
                "extended": {"base": str(base), "extra": str(extra), "extra_config": extra_manifest.get("config"),
                             "tag": tag, "added_train": len(added)},
                "clips": sum(map(len, lists.values())), "splits": {s: len(v) for s, v in lists.items()},
                "fps": base_manifest.get("fps")}
    (out / "corpus.json").write_text(json.dumps(manifest, indent=1))
    log(f"wrote {out}: {len(splits['train'])} + {len(added)} train clips, BASE's {len(splits['val'])} val and "
        f"{len(splits['test'])} test clips")
    return manifest


__all__ = ["extend_corpus", "renamed"]
