"""The procedural corpus on disk: layout, determinism, physics, held-out split, mirrors, stats CLI."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from parco.cli import main as cli_main
from parco.corpus import checks
from parco.corpus.build import CorpusConfig, build_corpus
from parco.corpus.spec import HELDOUT_PAIRS
from parco.data.layout import read_names, read_texts
from parco.features import decode
from parco.skeleton import SMPL22, mirror_map


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus") / "c"
    build_corpus(root, CorpusConfig(clips=40, seed=7, heldout_rate=0.3), jobs=1, log=lambda *_: None)
    return root


def _names(root):
    return read_names(root / "all.txt")


def test_layout_shapes_and_splits(corpus):
    names = _names(corpus)
    assert len(names) == 40 and len(set(names)) == 40
    splits = {s: read_names(corpus / f"{s}.txt") for s in ("train", "val", "test")}
    assert sorted(sum(splits.values(), [])) == sorted(names)  # a partition of all clips
    assert splits["train"] and splits["test"]
    for name in names:
        joints = np.load(corpus / "new_joints" / f"{name}.npy")
        vecs = np.load(corpus / "new_joint_vecs" / f"{name}.npy")
        assert joints.dtype == np.float32 and vecs.dtype == np.float32
        assert joints.shape[1:] == (22, 3) and 41 <= joints.shape[0] <= 200  # 2-10 s at 20 fps
        assert vecs.shape == (joints.shape[0] - 1, 263)
        assert read_texts(corpus / "texts" / f"{name}.txt")
        assert json.loads((corpus / "labels" / f"{name}.json").read_text())["frames"] == joints.shape[0]
    mean, std = np.load(corpus / "Mean.npy"), np.load(corpus / "Std.npy")
    assert mean.shape == std.shape == (263,) and (std > 0).all()
    train = np.concatenate([np.load(corpus / "new_joint_vecs" / f"{n}.npy") for n in splits["train"]])
    np.testing.assert_allclose(mean, train.mean(0), atol=1e-4)
    # HumanML3D convention: std averaged within each feature group (here: the 21x3 ric block)
    np.testing.assert_allclose(std[4:67], train[:, 4:67].std(0).mean(), rtol=1e-3)
    assert json.loads((corpus / "corpus.json").read_text())["clips"] == 40


def test_features_decode_back_to_the_joints(corpus):
    for name in _names(corpus)[:8]:
        joints = np.load(corpus / "new_joints" / f"{name}.npy")
        vecs = np.load(corpus / "new_joint_vecs" / f"{name}.npy")
        np.testing.assert_allclose(decode(vecs), joints[:-1], atol=2e-4)


def test_stance_feet_planted_no_floor_penetration_human_ranges(corpus):
    for name in _names(corpus):
        joints = np.load(corpus / "new_joints" / f"{name}.npy").astype(np.float64)
        lab = json.loads((corpus / "labels" / f"{name}.json").read_text())
        stance = checks.contacts_from_intervals(lab["contacts"], joints.shape[0])
        assert stance.any(axis=1).all(), name  # both feet stand somewhere in every clip
        assert checks.stance_foot_speed(joints, stance) < 0.01, name  # < 1 cm per frame
        assert checks.min_height(joints) > -1e-5, name
        assert checks.bone_length_error(joints) < 1e-5, name  # FK: reference bone lengths exactly
        assert checks.angle_violations(joints) == [], name


def test_heldout_compositions_absent_from_train_and_val(corpus):
    held = json.loads((corpus / "heldout.json").read_text())
    assert [tuple(p) for p in held["pairs"]] == list(HELDOUT_PAIRS)
    test = set(read_names(corpus / "test.txt"))
    assert held["test_clips"] and set(held["test_clips"]) <= test
    for split in ("train", "val"):
        for name in read_names(corpus / f"{split}.txt"):
            lab = json.loads((corpus / "labels" / f"{name}.json").read_text())
            assert lab["heldout_pairs"] == []
            for seg in lab["segments"]:
                acts = set(seg["actions"])
                assert not any(a in acts and b in acts for a, b in HELDOUT_PAIRS), (name, acts)


def _swap_lr(line: str) -> str:
    return re.sub(r"\b(left|right)\b", lambda m: {"left": "right", "right": "left"}[m.group(1)], line)


def test_mirrored_clip_swaps_left_and_right(corpus):
    names = [n for n in _names(corpus) if not n.startswith("M")]
    perm = list(mirror_map(SMPL22))
    swapped_words = 0
    for name in names:
        orig = (corpus / "texts" / f"{name}.txt").read_text().splitlines()
        mirr = (corpus / "texts" / f"M{name}.txt").read_text().splitlines()
        assert [_swap_lr(line) for line in orig] == mirr
        swapped_words += sum(len(re.findall(r"\b(left|right)\b", line)) for line in orig)
        j = np.load(corpus / "new_joints" / f"{name}.npy")
        m = np.load(corpus / "new_joints" / f"M{name}.npy")
        reflected = j[:, perm] * np.array([-1.0, 1.0, 1.0])
        # same motion reflected; only the skeleton's own left/right bone-length asymmetry differs
        assert np.abs(reflected - m).max() < 0.05, name
        lab, labm = (json.loads((corpus / "labels" / f"{n}.json").read_text()) for n in (name, f"M{name}"))
        swap = {"L_Arm": "R_Arm", "R_Arm": "L_Arm", "L_Leg": "R_Leg", "R_Leg": "L_Leg"}
        expected = {swap.get(part, part): json.loads(re.sub("left|right", lambda m: _swap_lr(m.group(0)),
                                                            json.dumps(entries)))
                    for part, entries in lab["parts"].items()}
        assert expected == labm["parts"]
        assert lab["contacts"] == {"left": labm["contacts"]["right"], "right": labm["contacts"]["left"]}
        assert labm["mirror_of"] == name
    assert swapped_words > 0


def test_build_is_deterministic_and_independent_of_workers(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    build_corpus(a, CorpusConfig(clips=8, seed=3), jobs=1, log=lambda *_: None)
    build_corpus(b, CorpusConfig(clips=8, seed=3), jobs=2, log=lambda *_: None)
    build_corpus(c, CorpusConfig(clips=8, seed=4, features=False), jobs=1, log=lambda *_: None)
    for name in _names(a):
        for sub, ext in (("new_joints", "npy"), ("new_joint_vecs", "npy"), ("texts", "txt"), ("labels", "json")):
            assert (a / sub / f"{name}.{ext}").read_bytes() == (b / sub / f"{name}.{ext}").read_bytes()
    assert (a / "Mean.npy").read_bytes() == (b / "Mean.npy").read_bytes()
    assert (a / "texts" / "000000.txt").read_text() != (c / "texts" / "000000.txt").read_text()
    assert not (c / "Mean.npy").exists()


def test_redraw_keeps_clips_splits_and_captions_and_draws_the_motion_again(corpus, tmp_path):
    """--redraw K: the same names, splits, caption texts, held-out list and per-part actions as the build it redraws,
    other motion (a second real draw for the same texts); deterministic in K, another K another draw."""
    a, b = tmp_path / "a", tmp_path / "b"
    build_corpus(a, CorpusConfig(clips=40, seed=7, heldout_rate=0.3, redraw=1), jobs=1, log=lambda *_: None)
    build_corpus(b, CorpusConfig(clips=40, seed=7, heldout_rate=0.3, redraw=2), jobs=1, log=lambda *_: None)
    for f in ("all.txt", "train.txt", "val.txt", "test.txt"):
        assert (a / f).read_text() == (corpus / f).read_text()
    held = json.loads((corpus / "heldout.json").read_text())
    assert json.loads((a / "heldout.json").read_text()) == held and held["test_clips"]
    moved = 0
    for name in _names(corpus):
        texts = [[c.caption for c in read_texts(root / "texts" / f"{name}.txt")] for root in (corpus, a)]
        assert texts[0] == texts[1] and texts[0]
        labels = [json.loads((root / "labels" / f"{name}.json").read_text()) for root in (corpus, a)]
        assert [s["actions"] for s in labels[0]["segments"]] == [s["actions"] for s in labels[1]["segments"]]
        assert {p: [x["action"] for x in v] for p, v in labels[0]["parts"].items()} == \
               {p: [x["action"] for x in v] for p, v in labels[1]["parts"].items()}
        joints = [np.load(root / "new_joints" / f"{name}.npy") for root in (corpus, a, b)]
        moved += joints[0].shape != joints[1].shape or not np.allclose(joints[0], joints[1])
        assert joints[1].shape != joints[2].shape or not np.allclose(joints[1], joints[2])
        assert len(np.load(a / "new_joint_vecs" / f"{name}.npy")) == len(joints[1]) - 1
    assert moved == 40
    again = tmp_path / "again"
    build_corpus(again, CorpusConfig(clips=4, seed=7, heldout_rate=0.3, redraw=1), jobs=1, log=lambda *_: None)
    assert (again / "new_joints" / "000001.npy").read_bytes() == (a / "new_joints" / "000001.npy").read_bytes()


def test_redrawn_spec_keeps_family_side_and_what_the_caption_says():
    from parco.corpus.spec import redrawn, sample_clip
    from parco.corpus.text import template_key

    rng, changed = np.random.default_rng(0), 0
    for _ in range(200):
        spec = sample_clip(rng, heldout_rate=0.3)
        new = redrawn(spec, rng, template_key)
        assert new.text_seed == spec.text_seed and len(new.segments) == len(spec.segments)
        for s0, s1 in zip(spec.segments, new.segments):
            acts = [(x, y) for x, y in zip((s0.root, s0.leg, s0.backbone, *s0.arms), (s1.root, s1.leg, s1.backbone,
                                                                                      *s1.arms))]
            assert len(s0.arms) == len(s1.arms)
            for x, y in acts:
                assert (x is None) == (y is None)
                if x is not None:
                    assert (y.name, y.side, template_key(y)) == (x.name, x.side, template_key(x))
                    changed += y.params != x.params
    assert changed > 500


def test_cli_stats_and_errors(corpus, tmp_path, capsys):
    assert cli_main(["corpus", "stats", str(corpus)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"clips\s+40", out) and "vocabulary" in out and "max stance-foot speed" in out
    assert cli_main(["corpus", "stats", str(corpus), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["clips"] == 40 and stats["max_stance_foot_speed_m_per_frame"] < 0.01
    assert stats["min_foot_height_m"] >= -1e-5 and stats["vocabulary"] > 40 and stats["actions_clips"]
    assert cli_main(["corpus", "build", str(corpus), "--clips", "2"]) == 2  # refuses a non-empty corpus folder
    assert "already holds a corpus" in capsys.readouterr().err
    assert cli_main(["corpus", "stats", str(tmp_path / "nothing")]) == 2
    assert cli_main(["corpus", "build", str(tmp_path / "x"), "--clips", "0"]) == 2
    assert cli_main(["corpus", "build", str(tmp_path / "y"), "--clips", "2", "--redraw", "-1"]) == 2
    assert "--redraw must be >= 0" in capsys.readouterr().err and not (tmp_path / "y").exists()


@pytest.mark.needs_data
def test_stats_on_real_humanml3d_sample(shared_sample):
    from parco.corpus.stats import corpus_stats
    s = corpus_stats(shared_sample)
    assert s["clips"] >= 1 and s["frames"] > 0 and s["captions"] == 0  # sample ships no texts
    # stance from the published contact channels: displacement below sqrt(0.002) m per frame
    assert 0.0 < s["max_stance_foot_speed_m_per_frame"] < np.sqrt(0.002) + 1e-6


def test_extend_adds_only_the_extra_train_clips_and_keeps_the_base_evaluation(corpus, tmp_path, capsys):
    extra = tmp_path / "extra"
    build_corpus(extra, CorpusConfig(clips=20, seed=8, heldout_rate=0.3), jobs=1, log=lambda *_: None)
    out = tmp_path / "out"
    assert cli_main(["corpus", "extend", str(corpus), str(extra), str(out), "--tag", "3"]) == 0
    base_train, extra_train = read_names(corpus / "train.txt"), read_names(extra / "train.txt")
    added = ["M3" + n[2:] if n.startswith("M") else "3" + n[1:] for n in extra_train]
    assert read_names(out / "train.txt") == base_train + added
    for split in ("val", "test"):
        assert read_names(out / f"{split}.txt") == read_names(corpus / f"{split}.txt")
    for name, src in [(n, corpus / "new_joint_vecs" / f"{n}.npy") for n in base_train[:2]] + \
            [(a, extra / "new_joint_vecs" / f"{n}.npy") for a, n in zip(added[:2], extra_train[:2])]:
        np.testing.assert_array_equal(np.load(out / "new_joint_vecs" / f"{name}.npy"), np.load(src))
    assert (out / "texts" / f"{added[0]}.txt").read_text() == (extra / "texts" / f"{extra_train[0]}.txt").read_text()
    np.testing.assert_array_equal(np.load(out / "Mean.npy"), np.load(corpus / "Mean.npy"))
    assert json.loads((out / "heldout.json").read_text()) == json.loads((corpus / "heldout.json").read_text())
    assert json.loads((out / "corpus.json").read_text())["extended"]["added_train"] == len(added)
    # tagging the same names again collides; nothing is written
    assert cli_main(["corpus", "extend", str(out), str(extra), str(tmp_path / "again"), "--tag", "3"]) == 2
    assert "collide" in capsys.readouterr().err and not (tmp_path / "again").exists()


def test_extend_refuses_extra_train_clips_showing_a_heldout_composition(corpus, tmp_path, capsys):
    extra = tmp_path / "extra"
    build_corpus(extra, CorpusConfig(clips=10, seed=9, heldout_rate=0.0), jobs=1, log=lambda *_: None)
    name = read_names(extra / "train.txt")[0]
    a, b = HELDOUT_PAIRS[0]
    (extra / "labels" / f"{name}.json").write_text(json.dumps(   # a train clip that shows a held-out pair
        {"Root": [{"action": a, "start": 0.0, "end": 2.0}], "R_Arm": [{"action": b, "start": 0.5, "end": 1.5}]}))
    assert cli_main(["corpus", "extend", str(corpus), str(extra), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "held-out composition" in err and name in err and not (tmp_path / "out").exists()
    assert cli_main(["corpus", "extend", str(corpus), str(tmp_path / "nope"), str(tmp_path / "out")]) == 2
    assert "no complete corpus" in capsys.readouterr().err
