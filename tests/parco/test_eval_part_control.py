"""Part classifier learns on a tiny labelled dataset; part accuracy and left-right exchange scoring."""
from __future__ import annotations

import numpy as np
import pytest

from parco.eval.part_classifier import PartClassifier, train_part_classifier
from parco.eval.part_control import left_right_exchange, load_labelled_clips, part_accuracy
from parco.eval.part_labels import Interval, mirror_labels
from parco.eval.synthetic import ACTIONS, synth_clip, write_synthetic_dataset
from parco.text import swap_left_right


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small networks run several times faster on one thread on the shared 2-core machine."""
    from parco.eval.threads import torch_threads

    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = write_synthetic_dataset(tmp_path_factory.mktemp("synth"), n_clips=160)
    mean, std = np.load(root / "Mean.npy"), np.load(root / "Std.npy")
    train = load_labelled_clips(root, "train")
    clf, info = train_part_classifier([c.motion for c in train], [c.labels for c in train], mean, std,
                                      steps=150, batch=16, lr=3e-3, hidden=32)
    return root, clf, info


def _text_driven(side_override=None):
    """A fake text-to-motion model that renders the synthetic signature named by the text."""
    def generate(texts, rng):
        out = []
        for t in texts:
            side = side_override or ("left" if "left" in t else "right")
            action = next(a for a in ACTIONS if a in t)
            out.append(synth_clip(rng, 263, side, action, 120))
        return out
    return generate


def test_classifier_learns_parts_and_actions(setup):
    root, clf, info = setup
    assert set(clf.cfg.classes["L_Arm"]) == set(ACTIONS) and clf.cfg.classes["Root"] == ["stand"]
    test = load_labelled_clips(root, "test")
    real = part_accuracy(clf, test, None)
    assert real["prompts"] == 2 * len(test)        # both paraphrases of every clip
    assert real["part_accuracy"] > 0.9 and real["active_part_accuracy"] > 0.85, real


def test_part_accuracy_reconstruct_passes_the_real_motions_through(setup):
    root, clf, _ = setup
    test = load_labelled_clips(root, "test")
    real = part_accuracy(clf, test, None)
    same = part_accuracy(clf, test, None, reconstruct=lambda m: m.copy())
    still = part_accuracy(clf, test, None, reconstruct=lambda m: np.repeat(m[:1], len(m), axis=0))
    assert same["part_accuracy"] == real["part_accuracy"]
    assert still["active_part_accuracy"] < real["active_part_accuracy"] - 0.3   # a frozen pose loses the limb actions


def test_part_accuracy_of_a_side_blind_generator_drops(setup):
    root, clf, _ = setup
    test = load_labelled_clips(root, "test")
    good = part_accuracy(clf, test, _text_driven())
    blind = part_accuracy(clf, test, _text_driven(side_override="left"))
    assert good["active_part_accuracy"] > 0.85
    assert blind["prompt_accuracy"] < good["prompt_accuracy"] - 0.3


def test_per_prompt_rows_add_up_to_the_aggregate_and_count_extra_actions(setup):
    root, clf, _ = setup
    test = load_labelled_clips(root, "test")
    for gen in (_text_driven(), _text_driven(side_override="left")):
        r = part_accuracy(clf, test, gen, per_prompt=True)
        rows = r["per_prompt"]
        assert [x["text"] for x in rows] == [t for c in test for t in c.texts]
        assert np.mean([v for x in rows for v in x["parts"].values()]) == pytest.approx(r["part_accuracy"])
        assert "per_prompt" not in part_accuracy(clf, test, gen)
    blind = rows    # the side-blind model puts every right-side action on the left: an extra action there
    wrong = [x for x in blind if "right" in x["text"] and not x["parts"]["L_Arm"]]
    assert wrong and all(x["extra"] >= 1 for x in wrong)


def test_left_right_exchange_scores(setup):
    root, clf, _ = setup
    clips = load_labelled_clips(root, "test") + load_labelled_clips(root, "train")
    good = left_right_exchange(clf, clips, _text_driven(), n_prompts=100)
    assert good["prompts"] == 100 and good["success"] > 0.85 and good["success_side_only"] > 0.85
    blind = left_right_exchange(clf, clips, _text_driven(side_override="right"), n_prompts=100)
    assert blind["success"] < 0.1 and 0.3 < blind["success_swapped_only"] < 0.7
    assert blind["success_side_only"] < 0.1
    # right side, wrong action: the side-only score still credits it, the strict one does not
    def wrong_action(texts, rng):
        return _text_driven()([t.replace("wave", "punch").replace("raise", "swing") for t in texts], rng)
    mixed = left_right_exchange(clf, clips, wrong_action, n_prompts=100)
    assert mixed["success_side_only"] > 0.85 and mixed["success"] < 0.7


def test_save_load_predicts_the_same(setup, tmp_path):
    root, clf, _ = setup
    clf.save(tmp_path / "clf.safetensors")
    back = PartClassifier.load(tmp_path / "clf.safetensors")
    m = load_labelled_clips(root, "test")[0].motion
    assert back.predict(m) == clf.predict(m)
    np.testing.assert_allclose(back.frame_probs(m)["L_Arm"], clf.frame_probs(m)["L_Arm"], atol=1e-6)


def test_mirror_and_swap_helpers():
    lab = {"L_Arm": (Interval("wave", 0, 1),), "R_Leg": (Interval("kick", 1, 2),),
           "Root": (Interval("turn_left", 0, 2),), "R_Arm": (), "L_Leg": (), "Backbone": ()}
    m = mirror_labels(lab)
    assert m["R_Arm"][0].action == "wave" and m["L_Leg"][0].action == "kick"
    assert m["Root"][0].action == "turn_right" and m["L_Arm"] == ()
    assert swap_left_right("Left hand up, then the right foot; leftover") == "Right hand up, then the left foot; leftover"
